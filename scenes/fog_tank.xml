<?xml version="1.0" encoding="utf-8"?>
<!-- A lamp outside the fog it lights: a glass-less (null-BSDF) tank of fog, 2 x 1.2 x 1.2 m, standing on a
     diffuse floor, lit by a spot lamp 1.2 m to the left of it and 0.6 m above its top, in the air (vacuum)
     outside; the camera is outside too. The beam enters the tank through its left face (and the top's left
     end) and crosses it lengthwise, fading and reddening (bluish fog: red travels further), then lights the
     floor beyond it: light paths cross the vacuum, then the fog (the light path's transmittance G,
     mitsuba_airlight/model/light_paths.py). HG g 0.3. sigma_t (0.45, 0.7, 0.95) /m: optical depth along the
     tank 0.9 - 1.9 by channel. -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="res_x" value="256"/>
    <default name="res_y" value="256"/>
    <default name="sigma_t" value="0.45, 0.7, 0.95"/>
    <default name="scale" value="1"/>
    <default name="albedo" value="0.9"/>
    <default name="g" value="0.3"/>
    <default name="lamp" value="60, 55, 45"/>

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
        <float name="fov" value="45"/>
        <transform name="to_world">
            <lookat origin="0.6, 1.5, 5.0" target="0.1, 0.55, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res_x"/>
            <integer name="height" value="$res_y"/>
        </film>
    </sensor>

    <!-- the tank: cube [-1, 1]^3 scaled to 2 x 1.2 x 1.2 m, standing on the floor (y in [0, 1.2]) -->
    <shape type="cube" id="tank">
        <transform name="to_world">
            <scale x="1" y="0.6" z="0.6"/>
            <translate y="0.6"/>
        </transform>
        <bsdf type="null"/>
        <ref name="interior" id="fog"/>
    </shape>

    <!-- the lamp, in the air left of the tank, aimed along it and slightly down -->
    <emitter type="spot" id="lamp">
        <transform name="to_world">
            <lookat origin="-2.2, 1.8, 0.2" target="0.6, 0.5, 0" up="0, 1, 0"/>
        </transform>
        <rgb name="intensity" value="$lamp"/>
        <float name="cutoff_angle" value="18"/>
        <float name="beam_width" value="12"/>
    </emitter>

    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <rotate x="1" angle="-90"/>
            <scale value="8"/>
            <translate y="-0.002"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.4"/>
        </bsdf>
    </shape>
</scene>
