<?xml version="1.0" encoding="utf-8"?>
<!-- Wavelength-dependent fog: RGB extinction (blue is scattered and absorbed most), and two coloured
     point lights (orange and cyan) over a grey floor. Isotropic-ish HG (g = 0.2). Camera in the fog. -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="res_x" value="256"/>
    <default name="res_y" value="256"/>
    <default name="sigma_t" value="0.08, 0.18, 0.35"/>
    <default name="scale" value="1"/>
    <default name="albedo" value="0.9, 0.85, 0.8"/>
    <default name="g" value="0.2"/>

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
        <float name="fov" value="60"/>
        <transform name="to_world">
            <lookat origin="0, 1.2, 6" target="0, 0.6, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res_x"/>
            <integer name="height" value="$res_y"/>
        </film>
    </sensor>

    <emitter type="point" id="orange">
        <point name="position" x="-1.6" y="1.0" z="-0.5"/>
        <rgb name="intensity" value="40, 16, 3"/>
    </emitter>
    <emitter type="point" id="cyan">
        <point name="position" x="1.8" y="1.3" z="-1.5"/>
        <rgb name="intensity" value="4, 20, 45"/>
    </emitter>

    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <rotate x="1" angle="-90"/>
            <scale value="20"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.35"/>
        </bsdf>
    </shape>
</scene>
