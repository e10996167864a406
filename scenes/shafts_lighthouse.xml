<?xml version="1.0" encoding="utf-8"?>
<!-- Light shafts (volumetric shadows): the seed paper's lighthouse (scenes/lighthouse.xml: thick brume,
     HG g = 0.7, the two-lobed beam of two back-to-back spots at 19.7 m, azimuths 70 / 250 degrees, tilted
     2 degrees down, cutoff 9, beam 6 degrees; the same camera, tower, sea and "ship's lamp") with what
     lighthouse.xml had to leave out because airlight did not model volumetric shadows:
     * a LANTERN around the lamp instead of the small dark sphere below it: a gallery floor (below the
       cones), a roof (above them), 8 vertical iron mullions (radius 6 cm) on a 0.75 m circle, one of them
       at each beam's azimuth (9.2 degrees at the lamp, of the cone's 18), and a horizontal glazing bar
       (a 6 cm ring on the same circle at the beams' axis height): each beam leaves the lantern split by
       dark slits, widening with distance; the horizontal one is a near-horizontal slab of dark fog that
       the camera, 10 degrees below the lamp, sees nearly edge-on (the vertical one contains the beam axis
       and is seen obliquely: fainter);
     * a KEEPER'S LAMP at the tower's foot, 2.5 m from the tower's axis, 2.2 m up, straight BEHIND the
       tower from the camera: the tower (radius 1.1 m) hides 52 degrees of its light around the direction
       towards the camera, the forward-scattered part that g 0.7 makes bright, so the tower stands dark
       in front of its glow, flanked by two lit lobes (lighthouse.xml moved its tower light behind the
       camera, the ship's lamp, because of such a shadow; the ship's lamp is kept: its shadows stay hidden).
     Camera in the fog 78 m from the lamp (optical depth 0.93; 0.94 to the keeper's lamp). -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="res_x" value="512"/>
    <default name="res_y" value="288"/>
    <default name="sigma_t" value="0.012"/>
    <default name="scale" value="1"/>
    <default name="albedo" value="0.95"/>
    <default name="g" value="0.7"/>
    <default name="beam" value="100000, 85000, 60000"/>
    <default name="ship" value="12000, 9600, 6800"/>
    <default name="keeper" value="1200, 900, 480"/>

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
        <string name="fov_axis" value="x"/>
        <transform name="to_world">
            <lookat origin="-30, 6, 70" target="0, 13, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res_x"/>
            <integer name="height" value="$res_y"/>
        </film>
    </sensor>

    <!-- the two-lobed beam: two spots back to back at the lamp (local +z = beam axis) -->
    <emitter type="spot" id="beam_a">
        <transform name="to_world">
            <lookat origin="0, 19.7, 0" target="3.418, 19.35, 9.391" up="0, 1, 0"/>
        </transform>
        <rgb name="intensity" value="$beam"/>
        <float name="cutoff_angle" value="9"/>
        <float name="beam_width" value="6"/>
    </emitter>
    <emitter type="spot" id="beam_b">
        <transform name="to_world">
            <lookat origin="0, 19.7, 0" target="-3.418, 19.35, -9.391" up="0, 1, 0"/>
        </transform>
        <rgb name="intensity" value="$beam"/>
        <float name="cutoff_angle" value="9"/>
        <float name="beam_width" value="6"/>
    </emitter>

    <!-- the ship's lamp (as in lighthouse.xml): a point light 20 m behind the camera on the line from
         (0, 18.45, 0) (inside the tower) through the camera at (-30, 6, 70): it lights the tower and the sea
         from the camera's side, and the shadows it casts lie behind their occluders as the camera sees them -->
    <emitter type="point" id="ship">
        <point name="position" x="-37.775" y="2.773" z="88.142"/>
        <rgb name="intensity" value="$ship"/>
    </emitter>

    <bsdf type="diffuse" id="iron">
        <rgb name="reflectance" value="0.05"/>
    </bsdf>

    <!-- the keeper's lamp at the tower's foot -->
    <emitter type="point" id="keeper">
        <point name="position" x="0.985" y="2.2" z="-2.298"/>
        <rgb name="intensity" value="$keeper"/>
    </emitter>

    <!-- tower: a thin cylinder from the sea to the gallery floor -->
    <shape type="cylinder" id="tower">
        <point name="p0" x="0" y="0" z="0"/>
        <point name="p1" x="0" y="19.0" z="0"/>
        <float name="radius" value="1.1"/>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.7, 0.68, 0.65"/>
        </bsdf>
    </shape>

    <!-- the lantern: gallery floor (top at 19.15 m; the cones' lower edge, 11 degrees below horizontal,
         is at 19.45 m over its 1.3 m radius), roof (from 20.35 m; the upper edge, 7 degrees above, is at
         19.82 m over the roof's 0.9 m radius), and the mullions between them -->
    <shape type="cylinder" id="gallery">
        <point name="p0" x="0" y="19.0" z="0"/>
        <point name="p1" x="0" y="19.15" z="0"/>
        <float name="radius" value="1.3"/>
        <ref id="iron"/>
    </shape>
    <shape type="disk" id="gallery_top">
        <transform name="to_world">
            <rotate x="1" angle="-90"/>
            <scale value="1.3"/>
            <translate y="19.15"/>
        </transform>
        <ref id="iron"/>
    </shape>
    <shape type="cylinder" id="roof">
        <point name="p0" x="0" y="20.35" z="0"/>
        <point name="p1" x="0" y="20.6" z="0"/>
        <float name="radius" value="0.9"/>
        <ref id="iron"/>
    </shape>
    <shape type="disk" id="roof_underside">
        <transform name="to_world">
            <rotate x="1" angle="90"/>
            <scale value="0.9"/>
            <translate y="20.35"/>
        </transform>
        <ref id="iron"/>
    </shape>
    <shape type="cylinder" id="mullion_0">
        <point name="p0" x="0.2565" y="19.15" z="0.7048"/>
        <point name="p1" x="0.2565" y="20.35" z="0.7048"/>
        <float name="radius" value="0.06"/>
        <ref id="iron"/>
    </shape>
    <shape type="cylinder" id="mullion_1">
        <point name="p0" x="-0.3170" y="19.15" z="0.6797"/>
        <point name="p1" x="-0.3170" y="20.35" z="0.6797"/>
        <float name="radius" value="0.06"/>
        <ref id="iron"/>
    </shape>
    <shape type="cylinder" id="mullion_2">
        <point name="p0" x="-0.7048" y="19.15" z="0.2565"/>
        <point name="p1" x="-0.7048" y="20.35" z="0.2565"/>
        <float name="radius" value="0.06"/>
        <ref id="iron"/>
    </shape>
    <shape type="cylinder" id="mullion_3">
        <point name="p0" x="-0.6797" y="19.15" z="-0.3170"/>
        <point name="p1" x="-0.6797" y="20.35" z="-0.3170"/>
        <float name="radius" value="0.06"/>
        <ref id="iron"/>
    </shape>
    <shape type="cylinder" id="mullion_4">
        <point name="p0" x="-0.2565" y="19.15" z="-0.7048"/>
        <point name="p1" x="-0.2565" y="20.35" z="-0.7048"/>
        <float name="radius" value="0.06"/>
        <ref id="iron"/>
    </shape>
    <shape type="cylinder" id="mullion_5">
        <point name="p0" x="0.3170" y="19.15" z="-0.6797"/>
        <point name="p1" x="0.3170" y="20.35" z="-0.6797"/>
        <float name="radius" value="0.06"/>
        <ref id="iron"/>
    </shape>
    <shape type="cylinder" id="mullion_6">
        <point name="p0" x="0.7048" y="19.15" z="-0.2565"/>
        <point name="p1" x="0.7048" y="20.35" z="-0.2565"/>
        <float name="radius" value="0.06"/>
        <ref id="iron"/>
    </shape>
    <shape type="cylinder" id="mullion_7">
        <point name="p0" x="0.6797" y="19.15" z="0.3170"/>
        <point name="p1" x="0.6797" y="20.35" z="0.3170"/>
        <float name="radius" value="0.06"/>
        <ref id="iron"/>
    </shape>

    <!-- a horizontal glazing bar: a ring (open tube) of radius 0.75 m, 6 cm tall, centred on the beams'
         axis height there (19.7 - 0.75 tan 2 = 19.674 m): it cuts a 4.6 degree slit through each beam's
         middle, a near-horizontal slab of dark fog that the camera, 10 degrees below the lamp, sees nearly
         edge-on -->
    <shape type="cylinder" id="glazing_bar">
        <point name="p0" x="0" y="19.644" z="0"/>
        <point name="p1" x="0" y="19.704" z="0"/>
        <float name="radius" value="0.75"/>
        <ref id="iron"/>
    </shape>

    <!-- the sea: a dark diffuse plane, 4 km across -->
    <shape type="rectangle" id="sea">
        <transform name="to_world">
            <rotate x="1" angle="-90"/>
            <scale value="2000"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.03, 0.04, 0.05"/>
        </bsdf>
    </shape>
</scene>
