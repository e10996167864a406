<?xml version="1.0" encoding="utf-8"?>
<!-- Light shafts (volumetric shadows): a spot beam broken by a window frame. A spot 4.2 m up shines
     down at 42 degrees onto a diffuse floor through a window frame 1 m in front of it, perpendicular to the
     beam axis and turned 30 degrees about it: a square frame of 4 bars (outer 0.94 m, opening 0.66 m,
     smaller than the cone's 0.81 m diameter there, so the frame cuts the cone's rim) and a cross of 0.14 m
     bars. The beam leaves the window as four square shafts separated by the cross's shadow slabs, which
     widen with distance from the lamp (0.14 m at the frame, 0.9 m at the floor, 6.3 m down the axis), and
     lights four panes on the floor. The camera, in the fog (sensor medium) 4.6 m to the side of the floor
     patch and below the lamp, looks up along the beam, so the slabs (planes through the lamp) are seen
     obliquely to nearly edge-on: dark stripes through the lit fog, not just on the floor.
     HG g 0.5 fog; sigma_t 0.12 /m: optical depth 0.76 lamp -> floor, 0.96 camera -> lamp. -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="res_x" value="256"/>
    <default name="res_y" value="256"/>
    <default name="sigma_t" value="0.12"/>
    <default name="scale" value="1"/>
    <default name="albedo" value="0.9"/>
    <default name="g" value="0.5"/>
    <default name="lamp" value="400, 360, 300"/>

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
            <lookat origin="3.2, 0.9, 3.4" target="-1.2, 2.0, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res_x"/>
            <integer name="height" value="$res_y"/>
        </film>
    </sensor>

    <!-- the spot (local +z = beam axis, down at 41.8 degrees towards +x) -->
    <emitter type="spot" id="lamp">
        <transform name="to_world">
            <lookat origin="-3.2, 4.2, 0" target="1.5, 0, 0" up="0, 1, 0"/>
        </transform>
        <rgb name="intensity" value="$lamp"/>
        <float name="cutoff_angle" value="22"/>
        <float name="beam_width" value="20"/>
    </emitter>

    <bsdf type="diffuse" id="wood">
        <rgb name="reflectance" value="0.35, 0.25, 0.15"/>
    </bsdf>

    <!-- the window frame, built in the spot's frame (local z = 1 m along the axis): 4 bars and a cross,
         the cross's horizontal bar in two halves either side of the vertical one -->
    <shape type="cube" id="frame_top">
        <transform name="to_world">
            <scale x="0.47" y="0.07" z="0.03"/>
            <translate x="0" y="0.4" z="1.0"/>
            <rotate z="1" angle="30"/>
            <lookat origin="-3.2, 4.2, 0" target="1.5, 0, 0" up="0, 1, 0"/>
        </transform>
        <ref id="wood"/>
    </shape>
    <shape type="cube" id="frame_bottom">
        <transform name="to_world">
            <scale x="0.47" y="0.07" z="0.03"/>
            <translate x="0" y="-0.4" z="1.0"/>
            <rotate z="1" angle="30"/>
            <lookat origin="-3.2, 4.2, 0" target="1.5, 0, 0" up="0, 1, 0"/>
        </transform>
        <ref id="wood"/>
    </shape>
    <shape type="cube" id="frame_left">
        <transform name="to_world">
            <scale x="0.07" y="0.33" z="0.03"/>
            <translate x="-0.4" y="0" z="1.0"/>
            <rotate z="1" angle="30"/>
            <lookat origin="-3.2, 4.2, 0" target="1.5, 0, 0" up="0, 1, 0"/>
        </transform>
        <ref id="wood"/>
    </shape>
    <shape type="cube" id="frame_right">
        <transform name="to_world">
            <scale x="0.07" y="0.33" z="0.03"/>
            <translate x="0.4" y="0" z="1.0"/>
            <rotate z="1" angle="30"/>
            <lookat origin="-3.2, 4.2, 0" target="1.5, 0, 0" up="0, 1, 0"/>
        </transform>
        <ref id="wood"/>
    </shape>
    <shape type="cube" id="cross_vertical">
        <transform name="to_world">
            <scale x="0.07" y="0.33" z="0.03"/>
            <translate x="0" y="0" z="1.0"/>
            <rotate z="1" angle="30"/>
            <lookat origin="-3.2, 4.2, 0" target="1.5, 0, 0" up="0, 1, 0"/>
        </transform>
        <ref id="wood"/>
    </shape>
    <shape type="cube" id="cross_horizontal_l">
        <transform name="to_world">
            <scale x="0.13" y="0.07" z="0.03"/>
            <translate x="-0.2" y="0" z="1.0"/>
            <rotate z="1" angle="30"/>
            <lookat origin="-3.2, 4.2, 0" target="1.5, 0, 0" up="0, 1, 0"/>
        </transform>
        <ref id="wood"/>
    </shape>
    <shape type="cube" id="cross_horizontal_r">
        <transform name="to_world">
            <scale x="0.13" y="0.07" z="0.03"/>
            <translate x="0.2" y="0" z="1.0"/>
            <rotate z="1" angle="30"/>
            <lookat origin="-3.2, 4.2, 0" target="1.5, 0, 0" up="0, 1, 0"/>
        </transform>
        <ref id="wood"/>
    </shape>

    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <rotate x="1" angle="-90"/>
            <scale value="20"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.5"/>
        </bsdf>
    </shape>
</scene>
