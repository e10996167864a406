<?xml version="1.0" encoding="utf-8"?>
<!-- Light shafts (volumetric shadows): a closed room (6 x 3 x 6 m; diffuse walls, floor and ceiling seen
     from inside: a cube with flipped normals) filled with fog and lit by one isotropic point lamp 0.5 m
     under the ceiling near the back wall. Two boxes on the floor between the lamp and the camera, a tall
     crate (0.7 x 1.8 x 0.7 m) and a low chest (1.0 x 1.0 x 0.7 m), cast shadow volumes towards the camera:
     wedges of unlit fog from each box's top down to its shadow on the floor (the crate's up to 4 m long), seen from the
     front of the room against the lamp's glow (HG g 0.4: the light scattered towards the camera is what the
     boxes cut off). volpath's max_depth = 2 lights the fog by single scattering only, so the fog inside a
     shadow volume is black: its darkness is what airlight's volumetric shadows must
     reproduce. Camera in the fog (sensor medium). sigma_t 0.15 /m: optical depth 0.9 across the room,
     0.79 camera -> lamp, 1.35 along its diagonal. -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="res_x" value="256"/>
    <default name="res_y" value="256"/>
    <default name="sigma_t" value="0.15"/>
    <default name="scale" value="1"/>
    <default name="albedo" value="0.9"/>
    <default name="g" value="0.4"/>
    <default name="lamp" value="30, 27, 22"/>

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
        <float name="fov" value="70"/>
        <transform name="to_world">
            <lookat origin="1.2, 1.3, 2.8" target="-0.2, 1.2, -2.0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res_x"/>
            <integer name="height" value="$res_y"/>
        </film>
    </sensor>

    <!-- the lamp: isotropic point light 0.5 m under the ceiling, 0.8 m from the back wall -->
    <emitter type="point" id="lamp">
        <point name="position" x="0.0" y="2.5" z="-2.2"/>
        <rgb name="intensity" value="$lamp"/>
    </emitter>

    <!-- the room: cube [-3, 3] x [0, 3] x [-3, 3], normals flipped (diffuse surfaces are one-sided) -->
    <shape type="cube" id="room">
        <transform name="to_world">
            <scale x="3" y="1.5" z="3"/>
            <translate y="1.5"/>
        </transform>
        <boolean name="flip_normals" value="true"/>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.45, 0.42, 0.38"/>
        </bsdf>
    </shape>

    <!-- a tall crate, left: 0.7 x 1.8 x 0.7 m, turned 20 degrees -->
    <shape type="cube" id="crate">
        <transform name="to_world">
            <scale x="0.35" y="0.9" z="0.35"/>
            <rotate y="1" angle="20"/>
            <translate x="-0.9" y="0.9" z="-1.1"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.5, 0.35, 0.2"/>
        </bsdf>
    </shape>
    <!-- a low chest, right: 1.0 x 1.0 x 0.7 m, turned -20 degrees -->
    <shape type="cube" id="chest">
        <transform name="to_world">
            <scale x="0.5" y="0.5" z="0.35"/>
            <rotate y="1" angle="-20"/>
            <translate x="0.9" y="0.5" z="-1.0"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.3, 0.4, 0.5"/>
        </bsdf>
    </shape>
</scene>
