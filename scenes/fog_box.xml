<?xml version="1.0" encoding="utf-8"?>
<!-- Fog confined to a 2 m cube with an invisible (null-BSDF) boundary; the camera is OUTSIDE the fog
     (in vacuum), a point light sits inside the cube, which stands on a diffuse floor. Rays enter and
     leave the medium through the cube's faces. sigma_t = 0.6 x scale 2 = 1.2 /m: optical depth centre -> face 1.2. -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="res_x" value="256"/>
    <default name="res_y" value="256"/>
    <default name="sigma_t" value="0.6"/>
    <default name="scale" value="2"/>
    <default name="albedo" value="0.9"/>
    <default name="g" value="0.0"/>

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
            <lookat origin="4, 3.5, 6" target="0, 0.9, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res_x"/>
            <integer name="height" value="$res_y"/>
        </film>
    </sensor>

    <!-- the fog volume: cube [-1, 1]^3 moved to stand on the floor (y in [0, 2]) -->
    <shape type="cube" id="fog_box">
        <transform name="to_world">
            <translate y="1"/>
        </transform>
        <bsdf type="null"/>
        <ref name="interior" id="fog"/>
    </shape>

    <emitter type="point" id="lamp">
        <point name="position" x="0" y="1" z="0"/>
        <rgb name="intensity" value="8, 7, 6"/>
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
