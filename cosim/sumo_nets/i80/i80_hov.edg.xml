<?xml version="1.0" encoding="UTF-8"?>
<!-- HOV variant of i80.edg.xml: NGSIM lane 1 (the leftmost lane: SUMO index 5 on the six-lane edges,
     6 on `aux`) is restricted to high-occupancy vehicles.  Everything else is identical.  Insert
     passenger cars with departLane="best"/"free"/"allowed" on this net: an explicit departLane onto the
     restricted lane is a fatal error at step time (sumo-notes §6). -->
<edges>
    <edge id="up"    from="n_up"    to="n_entry" numLanes="6" speed="29.06" width="3.7" priority="10">
        <lane index="5" allow="hov bus coach motorcycle emergency authority"/>
    </edge>
    <edge id="main1" from="n_entry" to="n_gore"  numLanes="6" speed="29.06" width="3.7" priority="10">
        <lane index="5" allow="hov bus coach motorcycle emergency authority"/>
    </edge>
    <edge id="aux"   from="n_gore"  to="n_drop"  numLanes="7" speed="29.06" width="3.7" priority="10">
        <lane index="6" allow="hov bus coach motorcycle emergency authority"/>
    </edge>
    <edge id="main2" from="n_drop"  to="n_exit"  numLanes="6" speed="29.06" width="3.7" priority="10">
        <lane index="5" allow="hov bus coach motorcycle emergency authority"/>
    </edge>
    <edge id="down"  from="n_exit"  to="n_down"  numLanes="6" speed="29.06" width="3.7" priority="10">
        <lane index="5" allow="hov bus coach motorcycle emergency authority"/>
    </edge>
    <edge id="ramp"  from="n_ramp"  to="n_gore"  numLanes="1" speed="20.0"  width="3.7" priority="5"
          shape="-250.0,-37.0 0.0,-27.0 140.0,-22.2"/>
</edges>
