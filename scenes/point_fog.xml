<?xml version="1.0" encoding="utf-8"?>
<!-- Isotropic point light in an infinite homogeneous isotropic fog; the camera is inside the fog.
     The simplest case of the analytic model (closed form, no phase-function fit).
     Optical depth camera -> light: 0.2 * 5 = 1. -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="res_x" value="256"/>
    <default name="res_y" value="256"/>
    <default name="sigma_t" value="0.2"/>
    <default name="scale" value="1"/>
    <default name="albedo" value="0.8"/>
    <default name="intensity" value="50"/>

    <integrator type="airlight"/>

    <medium type="homogeneous" id="fog">
        <rgb name="sigma_t" value="$sigma_t"/>
        <rgb name="albedo" value="$albedo"/>
        <float name="scale" value="$scale"/>
        <phase type="isotropic"/>
    </medium>

    <sensor type="perspective" id="sensor">
        <ref id="fog" name="medium"/>
        <float name="fov" value="60"/>
        <transform name="to_world">
            <lookat origin="0, 0, 5" target="0, 0, 0" up="0, 1, 0"/>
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
        <point name="position" x="0.6" y="0.3" z="0"/>
        <rgb name="intensity" value="$intensity"/>
    </emitter>
</scene>
