<?xml version="1.0" encoding="utf-8"?>
<!-- A foggy street at night: 16 sodium-coloured spot lights on poles, 8 on each side of a 10 m wide road,
     10 m apart, 6.5 m high, each tilted 25 degrees towards the road (cutoff 25, beam 18 degrees). The poles
     stand 1.1 m outboard of their lamps (34.6 degrees off the axis), the arms above them,
     and every pole and arm is at least 8.7 degrees outside every cone (checked numerically): no geometry
     blocks a beam, so the analytic integrator (no volumetric shadows yet) sees the same light as volpath.
     HG g = 0.5 fog; camera in the fog at eye height; the lamps fade into the fog down the street. -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="res_x" value="256"/>
    <default name="res_y" value="256"/>
    <default name="sigma_t" value="0.025"/>
    <default name="scale" value="1"/>
    <default name="albedo" value="0.9"/>
    <default name="g" value="0.5"/>
    <default name="lamp" value="300, 170, 60"/>

    <integrator type="airlight"/>

    <medium type="homogeneous" id="fog">
        <rgb name="sigma_t" value="$sigma_t"/>
        <rgb name="albedo" value="$albedo"/>
        <float name="scale" value="$scale"/>
        <phase type="hg">
            <float name="g" value="$g"/>
        </phase>
    </medium>

    <sensor type="perspective" id="sensor">
        <ref id="fog" name="medium"/>
        <float name="fov" value="50"/>
        <transform name="to_world">
            <lookat origin="-2, 1.7, 9" target="1, 3.4, -50" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res_x"/>
            <integer name="height" value="$res_y"/>
        </film>
    </sensor>

    <bsdf type="diffuse" id="metal">
        <rgb name="reflectance" value="0.15"/>
    </bsdf>

    <!-- the lamps (local +z = beam axis) -->
    <emitter type="spot" id="lamp_l0">
        <transform name="to_world">
            <lookat origin="-5, 6.5, -4" target="-2.887, 1.968, -4" up="0, 0, 1"/>
        </transform>
        <rgb name="intensity" value="$lamp"/>
        <float name="cutoff_angle" value="25"/>
        <float name="beam_width" value="18"/>
    </emitter>
    <emitter type="spot" id="lamp_l1">
        <transform name="to_world">
            <lookat origin="-5, 6.5, -14" target="-2.887, 1.968, -14" up="0, 0, 1"/>
        </transform>
        <rgb name="intensity" value="$lamp"/>
        <float name="cutoff_angle" value="25"/>
        <float name="beam_width" value="18"/>
    </emitter>
    <emitter type="spot" id="lamp_l2">
        <transform name="to_world">
            <lookat origin="-5, 6.5, -24" target="-2.887, 1.968, -24" up="0, 0, 1"/>
        </transform>
        <rgb name="intensity" value="$lamp"/>
        <float name="cutoff_angle" value="25"/>
        <float name="beam_width" value="18"/>
    </emitter>
    <emitter type="spot" id="lamp_l3">
        <transform name="to_world">
            <lookat origin="-5, 6.5, -34" target="-2.887, 1.968, -34" up="0, 0, 1"/>
        </transform>
        <rgb name="intensity" value="$lamp"/>
        <float name="cutoff_angle" value="25"/>
        <float name="beam_width" value="18"/>
    </emitter>
    <emitter type="spot" id="lamp_l4">
        <transform name="to_world">
            <lookat origin="-5, 6.5, -44" target="-2.887, 1.968, -44" up="0, 0, 1"/>
        </transform>
        <rgb name="intensity" value="$lamp"/>
        <float name="cutoff_angle" value="25"/>
        <float name="beam_width" value="18"/>
    </emitter>
    <emitter type="spot" id="lamp_l5">
        <transform name="to_world">
            <lookat origin="-5, 6.5, -54" target="-2.887, 1.968, -54" up="0, 0, 1"/>
        </transform>
        <rgb name="intensity" value="$lamp"/>
        <float name="cutoff_angle" value="25"/>
        <float name="beam_width" value="18"/>
    </emitter>
    <emitter type="spot" id="lamp_l6">
        <transform name="to_world">
            <lookat origin="-5, 6.5, -64" target="-2.887, 1.968, -64" up="0, 0, 1"/>
        </transform>
        <rgb name="intensity" value="$lamp"/>
        <float name="cutoff_angle" value="25"/>
        <float name="beam_width" value="18"/>
    </emitter>
    <emitter type="spot" id="lamp_l7">
        <transform name="to_world">
            <lookat origin="-5, 6.5, -74" target="-2.887, 1.968, -74" up="0, 0, 1"/>
        </transform>
        <rgb name="intensity" value="$lamp"/>
        <float name="cutoff_angle" value="25"/>
        <float name="beam_width" value="18"/>
    </emitter>
    <emitter type="spot" id="lamp_r0">
        <transform name="to_world">
            <lookat origin="5, 6.5, -4" target="2.887, 1.968, -4" up="0, 0, 1"/>
        </transform>
        <rgb name="intensity" value="$lamp"/>
        <float name="cutoff_angle" value="25"/>
        <float name="beam_width" value="18"/>
    </emitter>
    <emitter type="spot" id="lamp_r1">
        <transform name="to_world">
            <lookat origin="5, 6.5, -14" target="2.887, 1.968, -14" up="0, 0, 1"/>
        </transform>
        <rgb name="intensity" value="$lamp"/>
        <float name="cutoff_angle" value="25"/>
        <float name="beam_width" value="18"/>
    </emitter>
    <emitter type="spot" id="lamp_r2">
        <transform name="to_world">
            <lookat origin="5, 6.5, -24" target="2.887, 1.968, -24" up="0, 0, 1"/>
        </transform>
        <rgb name="intensity" value="$lamp"/>
        <float name="cutoff_angle" value="25"/>
        <float name="beam_width" value="18"/>
    </emitter>
    <emitter type="spot" id="lamp_r3">
        <transform name="to_world">
            <lookat origin="5, 6.5, -34" target="2.887, 1.968, -34" up="0, 0, 1"/>
        </transform>
        <rgb name="intensity" value="$lamp"/>
        <float name="cutoff_angle" value="25"/>
        <float name="beam_width" value="18"/>
    </emitter>
    <emitter type="spot" id="lamp_r4">
        <transform name="to_world">
            <lookat origin="5, 6.5, -44" target="2.887, 1.968, -44" up="0, 0, 1"/>
        </transform>
        <rgb name="intensity" value="$lamp"/>
        <float name="cutoff_angle" value="25"/>
        <float name="beam_width" value="18"/>
    </emitter>
    <emitter type="spot" id="lamp_r5">
        <transform name="to_world">
            <lookat origin="5, 6.5, -54" target="2.887, 1.968, -54" up="0, 0, 1"/>
        </transform>
        <rgb name="intensity" value="$lamp"/>
        <float name="cutoff_angle" value="25"/>
        <float name="beam_width" value="18"/>
    </emitter>
    <emitter type="spot" id="lamp_r6">
        <transform name="to_world">
            <lookat origin="5, 6.5, -64" target="2.887, 1.968, -64" up="0, 0, 1"/>
        </transform>
        <rgb name="intensity" value="$lamp"/>
        <float name="cutoff_angle" value="25"/>
        <float name="beam_width" value="18"/>
    </emitter>
    <emitter type="spot" id="lamp_r7">
        <transform name="to_world">
            <lookat origin="5, 6.5, -74" target="2.887, 1.968, -74" up="0, 0, 1"/>
        </transform>
        <rgb name="intensity" value="$lamp"/>
        <float name="cutoff_angle" value="25"/>
        <float name="beam_width" value="18"/>
    </emitter>

    <!-- poles and arms -->
    <shape type="cylinder"><point name="p0" x="-6.1" y="0" z="-4"/><point name="p1" x="-6.1" y="6.7" z="-4"/><float name="radius" value="0.1"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="-6.1" y="6.7" z="-4"/><point name="p1" x="-5" y="6.7" z="-4"/><float name="radius" value="0.06"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="-6.1" y="0" z="-14"/><point name="p1" x="-6.1" y="6.7" z="-14"/><float name="radius" value="0.1"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="-6.1" y="6.7" z="-14"/><point name="p1" x="-5" y="6.7" z="-14"/><float name="radius" value="0.06"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="-6.1" y="0" z="-24"/><point name="p1" x="-6.1" y="6.7" z="-24"/><float name="radius" value="0.1"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="-6.1" y="6.7" z="-24"/><point name="p1" x="-5" y="6.7" z="-24"/><float name="radius" value="0.06"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="-6.1" y="0" z="-34"/><point name="p1" x="-6.1" y="6.7" z="-34"/><float name="radius" value="0.1"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="-6.1" y="6.7" z="-34"/><point name="p1" x="-5" y="6.7" z="-34"/><float name="radius" value="0.06"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="-6.1" y="0" z="-44"/><point name="p1" x="-6.1" y="6.7" z="-44"/><float name="radius" value="0.1"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="-6.1" y="6.7" z="-44"/><point name="p1" x="-5" y="6.7" z="-44"/><float name="radius" value="0.06"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="-6.1" y="0" z="-54"/><point name="p1" x="-6.1" y="6.7" z="-54"/><float name="radius" value="0.1"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="-6.1" y="6.7" z="-54"/><point name="p1" x="-5" y="6.7" z="-54"/><float name="radius" value="0.06"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="-6.1" y="0" z="-64"/><point name="p1" x="-6.1" y="6.7" z="-64"/><float name="radius" value="0.1"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="-6.1" y="6.7" z="-64"/><point name="p1" x="-5" y="6.7" z="-64"/><float name="radius" value="0.06"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="-6.1" y="0" z="-74"/><point name="p1" x="-6.1" y="6.7" z="-74"/><float name="radius" value="0.1"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="-6.1" y="6.7" z="-74"/><point name="p1" x="-5" y="6.7" z="-74"/><float name="radius" value="0.06"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="6.1" y="0" z="-4"/><point name="p1" x="6.1" y="6.7" z="-4"/><float name="radius" value="0.1"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="6.1" y="6.7" z="-4"/><point name="p1" x="5" y="6.7" z="-4"/><float name="radius" value="0.06"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="6.1" y="0" z="-14"/><point name="p1" x="6.1" y="6.7" z="-14"/><float name="radius" value="0.1"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="6.1" y="6.7" z="-14"/><point name="p1" x="5" y="6.7" z="-14"/><float name="radius" value="0.06"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="6.1" y="0" z="-24"/><point name="p1" x="6.1" y="6.7" z="-24"/><float name="radius" value="0.1"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="6.1" y="6.7" z="-24"/><point name="p1" x="5" y="6.7" z="-24"/><float name="radius" value="0.06"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="6.1" y="0" z="-34"/><point name="p1" x="6.1" y="6.7" z="-34"/><float name="radius" value="0.1"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="6.1" y="6.7" z="-34"/><point name="p1" x="5" y="6.7" z="-34"/><float name="radius" value="0.06"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="6.1" y="0" z="-44"/><point name="p1" x="6.1" y="6.7" z="-44"/><float name="radius" value="0.1"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="6.1" y="6.7" z="-44"/><point name="p1" x="5" y="6.7" z="-44"/><float name="radius" value="0.06"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="6.1" y="0" z="-54"/><point name="p1" x="6.1" y="6.7" z="-54"/><float name="radius" value="0.1"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="6.1" y="6.7" z="-54"/><point name="p1" x="5" y="6.7" z="-54"/><float name="radius" value="0.06"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="6.1" y="0" z="-64"/><point name="p1" x="6.1" y="6.7" z="-64"/><float name="radius" value="0.1"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="6.1" y="6.7" z="-64"/><point name="p1" x="5" y="6.7" z="-64"/><float name="radius" value="0.06"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="6.1" y="0" z="-74"/><point name="p1" x="6.1" y="6.7" z="-74"/><float name="radius" value="0.1"/><ref id="metal"/></shape>
    <shape type="cylinder"><point name="p0" x="6.1" y="6.7" z="-74"/><point name="p1" x="5" y="6.7" z="-74"/><float name="radius" value="0.06"/><ref id="metal"/></shape>

    <!-- road (asphalt, 400 m) -->
    <shape type="rectangle" id="road">
        <transform name="to_world">
            <rotate x="1" angle="-90"/>
            <scale value="200"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.08"/>
        </bsdf>
    </shape>
</scene>
