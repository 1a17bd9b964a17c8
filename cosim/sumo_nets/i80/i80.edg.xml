<?xml version="1.0" encoding="UTF-8"?>
<!-- NGSIM I-80 edges.  `width` (not `laneWidth`) sets the 3.7 m lanes.  With the default
     spreadType="right" an edge's geometry is the LEFT border of its leftmost lane, so y = 0 is the left
     edge of lane 1 on every edge whatever its lane count.  SUMO lane index 0 is the rightmost lane:
     NGSIM lane = numLanes - index on the mainline edges, and aux_0 is NGSIM lane 7. -->
<edges>
    <edge id="up"    from="n_up"    to="n_entry" numLanes="6" speed="29.06" width="3.7" priority="10"/>
    <edge id="main1" from="n_entry" to="n_gore"  numLanes="6" speed="29.06" width="3.7" priority="10"/>
    <edge id="aux"   from="n_gore"  to="n_drop"  numLanes="7" speed="29.06" width="3.7" priority="10"/>
    <edge id="main2" from="n_drop"  to="n_exit"  numLanes="6" speed="29.06" width="3.7" priority="10"/>
    <edge id="down"  from="n_exit"  to="n_down"  numLanes="6" speed="29.06" width="3.7" priority="10"/>
    <!-- the ramp's left border converges on the mainline's right border (y = -22.2) at the gore, with a
         slope of 0.034 over the study area (PPUU's drawing: 0.035) -->
    <edge id="ramp"  from="n_ramp"  to="n_gore"  numLanes="1" speed="20.0"  width="3.7" priority="5"
          shape="-250.0,-37.0 0.0,-27.0 140.0,-22.2"/>
</edges>
