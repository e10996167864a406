<?xml version="1.0" encoding="utf-8"?>
<!-- Light shafts (volumetric shadows): a foggy street at night with three sodium spot lamps on poles
     (two on the left, one on the right, staggered 9 m apart down a 10 m wide road), 6 m high, each hanging
     from a short arm 0.7 m from its pole (the pole outboard and 0.5 m towards the camera), tilted 15 degrees
     towards the road, cutoff 40, beam 30 degrees: each pole stands INSIDE its lamp's cone below about 4.7 m
     (26 degrees off the axis 3 m below the lamp) and casts a wedge of unlit fog and a shadow streak on the
     road outboard of it. Two things cross the beams: a banner across the whole road (3.6-4.6 m high) 0.9 m
     in front of the nearest lamp, cutting its beam between 20 and 33 degrees from vertical on the camera's
     side (a dark band through that beam, and its shadow on the road), and a bar (0.3 m square, 8 m long)
     along the street under the right-hand lamp, whose shadow slab through the middle of that beam the camera
     sees nearly edge-on. Camera at eye height in the fog (sensor medium), looking down the street.
     HG g 0.5 fog, sigma_t 0.04 /m: optical depth 0.62 / 0.95 / 1.3 from the camera to the lamps; concrete
     road (0.3: the lit pools keep volpath's image mean well measured). -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="res_x" value="256"/>
    <default name="res_y" value="256"/>
    <default name="sigma_t" value="0.04"/>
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
        <float name="fov" value="55"/>
        <transform name="to_world">
            <lookat origin="1.0, 1.7, 10" target="-1, 3.4, -20" up="0, 1, 0"/>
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
        <rgb name="reflectance" value="0.2"/>
    </bsdf>

    <!-- the lamps (local +z = beam axis, 15 degrees off vertical towards the road) -->
    <emitter type="spot" id="lamp_l0">
        <transform name="to_world">
            <lookat origin="-4.4, 6.0, -4.0" target="-4.1412, 5.0341, -4.0" up="0, 0, 1"/>
        </transform>
        <rgb name="intensity" value="$lamp"/>
        <float name="cutoff_angle" value="40"/>
        <float name="beam_width" value="30"/>
    </emitter>
    <emitter type="spot" id="lamp_r0">
        <transform name="to_world">
            <lookat origin="4.4, 6.0, -13.0" target="4.1412, 5.0341, -13.0" up="0, 0, 1"/>
        </transform>
        <rgb name="intensity" value="$lamp"/>
        <float name="cutoff_angle" value="40"/>
        <float name="beam_width" value="30"/>
    </emitter>
    <emitter type="spot" id="lamp_l1">
        <transform name="to_world">
            <lookat origin="-4.4, 6.0, -22.0" target="-4.1412, 5.0341, -22.0" up="0, 0, 1"/>
        </transform>
        <rgb name="intensity" value="$lamp"/>
        <float name="cutoff_angle" value="40"/>
        <float name="beam_width" value="30"/>
    </emitter>

    <!-- poles (radius 0.14 m, inside the cones: 26 degrees off the axis 3 m below the lamp, the cutoff 40),
         arms and hoods (above the lamps, outside the cones) -->
    <shape type="cylinder" id="pole_l0">
        <point name="p0" x="-4.9" y="0" z="-3.5"/>
        <point name="p1" x="-4.9" y="6.35" z="-3.5"/>
        <float name="radius" value="0.14"/>
        <ref id="metal"/>
    </shape>
    <!-- arm from the pole's top to a cap 0.25 m above the lamp (above the cone) -->
    <shape type="cylinder" id="arm_l0">
        <point name="p0" x="-4.9" y="6.3" z="-3.5"/>
        <point name="p1" x="-4.4" y="6.3" z="-4.0"/>
        <float name="radius" value="0.05"/>
        <ref id="metal"/>
    </shape>
    <shape type="cylinder" id="hood_l0">
        <point name="p0" x="-4.4" y="6.15" z="-4.0"/>
        <point name="p1" x="-4.4" y="6.35" z="-4.0"/>
        <float name="radius" value="0.2"/>
        <ref id="metal"/>
    </shape>
    <shape type="cylinder" id="pole_r0">
        <point name="p0" x="4.9" y="0" z="-12.5"/>
        <point name="p1" x="4.9" y="6.35" z="-12.5"/>
        <float name="radius" value="0.14"/>
        <ref id="metal"/>
    </shape>
    <!-- arm from the pole's top to a cap 0.25 m above the lamp (above the cone) -->
    <shape type="cylinder" id="arm_r0">
        <point name="p0" x="4.9" y="6.3" z="-12.5"/>
        <point name="p1" x="4.4" y="6.3" z="-13.0"/>
        <float name="radius" value="0.05"/>
        <ref id="metal"/>
    </shape>
    <shape type="cylinder" id="hood_r0">
        <point name="p0" x="4.4" y="6.15" z="-13.0"/>
        <point name="p1" x="4.4" y="6.35" z="-13.0"/>
        <float name="radius" value="0.2"/>
        <ref id="metal"/>
    </shape>
    <shape type="cylinder" id="pole_l1">
        <point name="p0" x="-4.9" y="0" z="-21.5"/>
        <point name="p1" x="-4.9" y="6.35" z="-21.5"/>
        <float name="radius" value="0.14"/>
        <ref id="metal"/>
    </shape>
    <!-- arm from the pole's top to a cap 0.25 m above the lamp (above the cone) -->
    <shape type="cylinder" id="arm_l1">
        <point name="p0" x="-4.9" y="6.3" z="-21.5"/>
        <point name="p1" x="-4.4" y="6.3" z="-22.0"/>
        <float name="radius" value="0.05"/>
        <ref id="metal"/>
    </shape>
    <shape type="cylinder" id="hood_l1">
        <point name="p0" x="-4.4" y="6.15" z="-22.0"/>
        <point name="p1" x="-4.4" y="6.35" z="-22.0"/>
        <float name="radius" value="0.2"/>
        <ref id="metal"/>
    </shape>

    <!-- the banner across the road, 0.9 m in front of lamp_l0 (z = -3.1), 3.6-4.6 m high: it cuts that
         lamp's beam between 20 and 33 degrees from vertical towards the camera (the cone's edge there: 38) -->
    <shape type="cube" id="banner">
        <transform name="to_world">
            <scale x="5.0" y="0.5" z="0.03"/>
            <translate x="0" y="4.1" z="-3.1"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.5, 0.1, 0.1"/>
        </bsdf>
    </shape>
    <!-- a bar (a tram-line support beam, 0.3 x 0.3 m) along the street under lamp_r0, 0.4 m inboard of and
         1.2 m below it, 8 m long: its shadow is a slab through the middle of that beam, seen nearly
         edge-on by the camera looking down the street, and a dark strip on the road -->
    <shape type="cube" id="bar">
        <transform name="to_world">
            <scale x="0.15" y="0.15" z="4.0"/>
            <translate x="4.0" y="4.8" z="-13"/>
        </transform>
        <ref id="metal"/>
    </shape>

    <!-- the road: asphalt -->
    <shape type="rectangle" id="road">
        <transform name="to_world">
            <rotate x="1" angle="-90"/>
            <scale value="200"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.3"/>
        </bsdf>
    </shape>
</scene>
