<?xml version="1.0" encoding="utf-8"?>
<!-- A spot light shining obliquely down onto a diffuse floor through fog (HG g = 0.3): a visible cone
     of light ending in a bright ellipse on the floor. Camera inside the fog. -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="res_x" value="256"/>
    <default name="res_y" value="256"/>
    <default name="sigma_t" value="0.15"/>
    <default name="scale" value="1"/>
    <default name="albedo" value="0.9"/>
    <default name="g" value="0.3"/>
    <default name="intensity" value="60, 55, 45"/>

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
            <lookat origin="0, 2.2, 9" target="0, 1.4, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res_x"/>
            <integer name="height" value="$res_y"/>
        </film>
    </sensor>

    <!-- spot: local +z is the axis; angles in degrees -->
    <emitter type="spot" id="spot">
        <transform name="to_world">
            <lookat origin="-1.5, 4.5, -1" target="0.8, 0, 0.5" up="0, 1, 0"/>
        </transform>
        <rgb name="intensity" value="$intensity"/>
        <float name="cutoff_angle" value="22"/>
        <float name="beam_width" value="16"/>
    </emitter>

    <!-- diffuse floor: a 30 m x 30 m rectangle at y = 0 (rectangle is in local xy, normal +z) -->
    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <rotate x="1" angle="-90"/>
            <scale value="15"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.5"/>
        </bsdf>
    </shape>
</scene>
