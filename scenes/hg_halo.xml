<?xml version="1.0" encoding="utf-8"?>
<!-- Strongly forward-scattering fog (Henyey-Greenstein g = 0.9) around a point light seen head-on:
     a tight glow (halo) around the lamp. The camera is inside the fog. Optical depth to the light 0.6. -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="res_x" value="256"/>
    <default name="res_y" value="256"/>
    <default name="sigma_t" value="0.1"/>
    <default name="scale" value="1"/>
    <default name="albedo" value="0.95"/>
    <default name="g" value="0.9"/>
    <default name="intensity" value="100, 90, 75"/>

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
            <lookat origin="0, 0, 6" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res_x"/>
            <integer name="height" value="$res_y"/>
        </film>
    </sensor>

    <emitter type="point" id="lamp">
        <point name="position" x="0" y="0" z="0"/>
        <rgb name="intensity" value="$intensity"/>
    </emitter>
</scene>
