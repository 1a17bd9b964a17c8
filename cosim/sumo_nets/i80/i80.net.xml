<?xml version="1.0" encoding="UTF-8"?>

<!-- generated on 2026-12-14T05:16:14.795182+00:00 by Eclipse SUMO netconvert 1.28.0
<netconvertConfiguration xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/netconvertConfiguration.xsd">

    <input>
        <node-files value="i80.nod.xml"/>
        <edge-files value="i80.edg.xml"/>
        <connection-files value="i80.con.xml"/>
    </input>

    <output>
        <output-file value="/work/main/sumo_nets/i80/i80.net.xml.fd5l0_e6.tmp"/>
    </output>

    <processing>
        <offset.disable-normalization value="true"/>
    </processing>

    <junctions>
        <no-turnarounds value="true"/>
    </junctions>

</netconvertConfiguration>
-->

<net version="1.20" junctionCornerDetail="5" limitTurnSpeed="5.50" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/net_file.xsd">

    <location netOffset="0.00,0.00" convBoundary="-250.00,-37.00,653.00,0.00" origBoundary="-250.00,-37.00,653.00,0.00" projParameter="!"/>

    <edge id=":n_drop_0" function="internal">
        <lane id=":n_drop_0_0" index="0" speed="29.06" length="8.00" width="3.70" shape="246.00,-20.35 254.00,-20.35"/>
        <lane id=":n_drop_0_1" index="1" speed="29.06" length="8.00" width="3.70" shape="246.00,-16.65 254.00,-16.65"/>
        <lane id=":n_drop_0_2" index="2" speed="29.06" length="8.00" width="3.70" shape="246.00,-12.95 254.00,-12.95"/>
        <lane id=":n_drop_0_3" index="3" speed="29.06" length="8.00" width="3.70" shape="246.00,-9.25 254.00,-9.25"/>
        <lane id=":n_drop_0_4" index="4" speed="29.06" length="8.00" width="3.70" shape="246.00,-5.55 254.00,-5.55"/>
        <lane id=":n_drop_0_5" index="5" speed="29.06" length="8.00" width="3.70" shape="246.00,-1.85 254.00,-1.85"/>
    </edge>
    <edge id=":n_entry_0" function="internal">
        <lane id=":n_entry_0_0" index="0" speed="29.06" length="0.10" width="3.70" shape="0.00,-20.35 0.00,-20.35"/>
        <lane id=":n_entry_0_1" index="1" speed="29.06" length="0.10" width="3.70" shape="0.00,-16.65 0.00,-16.65"/>
        <lane id=":n_entry_0_2" index="2" speed="29.06" length="0.10" width="3.70" shape="0.00,-12.95 0.00,-12.95"/>
        <lane id=":n_entry_0_3" index="3" speed="29.06" length="0.10" width="3.70" shape="0.00,-9.25 0.00,-9.25"/>
        <lane id=":n_entry_0_4" index="4" speed="29.06" length="0.10" width="3.70" shape="0.00,-5.55 0.00,-5.55"/>
        <lane id=":n_entry_0_5" index="5" speed="29.06" length="0.10" width="3.70" shape="0.00,-1.85 0.00,-1.85"/>
    </edge>
    <edge id=":n_exit_0" function="internal">
        <lane id=":n_exit_0_0" index="0" speed="29.06" length="0.10" width="3.70" shape="503.00,-20.35 503.00,-20.35"/>
        <lane id=":n_exit_0_1" index="1" speed="29.06" length="0.10" width="3.70" shape="503.00,-16.65 503.00,-16.65"/>
        <lane id=":n_exit_0_2" index="2" speed="29.06" length="0.10" width="3.70" shape="503.00,-12.95 503.00,-12.95"/>
        <lane id=":n_exit_0_3" index="3" speed="29.06" length="0.10" width="3.70" shape="503.00,-9.25 503.00,-9.25"/>
        <lane id=":n_exit_0_4" index="4" speed="29.06" length="0.10" width="3.70" shape="503.00,-5.55 503.00,-5.55"/>
        <lane id=":n_exit_0_5" index="5" speed="29.06" length="0.10" width="3.70" shape="503.00,-1.85 503.00,-1.85"/>
    </edge>
    <edge id=":n_gore_0" function="internal">
        <lane id=":n_gore_0_0" index="0" speed="24.53" length="3.00" width="3.70" shape="138.49,-24.10 141.49,-24.05"/>
    </edge>
    <edge id=":n_gore_1" function="internal">
        <lane id=":n_gore_1_0" index="0" speed="29.06" length="3.00" width="3.70" shape="138.49,-20.35 141.49,-20.35"/>
        <lane id=":n_gore_1_1" index="1" speed="29.06" length="3.00" width="3.70" shape="138.49,-16.65 141.49,-16.65"/>
        <lane id=":n_gore_1_2" index="2" speed="29.06" length="3.00" width="3.70" shape="138.49,-12.95 141.49,-12.95"/>
        <lane id=":n_gore_1_3" index="3" speed="29.06" length="3.00" width="3.70" shape="138.49,-9.25 141.49,-9.25"/>
        <lane id=":n_gore_1_4" index="4" speed="29.06" length="3.00" width="3.70" shape="138.49,-5.55 141.49,-5.55"/>
        <lane id=":n_gore_1_5" index="5" speed="29.06" length="3.00" width="3.70" shape="138.49,-1.85 141.49,-1.85"/>
    </edge>

    <edge id="aux" from="n_gore" to="n_drop" priority="10">
        <lane id="aux_0" index="0" speed="29.06" length="104.51" width="3.70" acceleration="1" shape="141.49,-24.05 246.00,-24.05"/>
        <lane id="aux_1" index="1" speed="29.06" length="104.51" width="3.70" shape="141.49,-20.35 246.00,-20.35"/>
        <lane id="aux_2" index="2" speed="29.06" length="104.51" width="3.70" shape="141.49,-16.65 246.00,-16.65"/>
        <lane id="aux_3" index="3" speed="29.06" length="104.51" width="3.70" shape="141.49,-12.95 246.00,-12.95"/>
        <lane id="aux_4" index="4" speed="29.06" length="104.51" width="3.70" shape="141.49,-9.25 246.00,-9.25"/>
        <lane id="aux_5" index="5" speed="29.06" length="104.51" width="3.70" shape="141.49,-5.55 246.00,-5.55"/>
        <lane id="aux_6" index="6" speed="29.06" length="104.51" width="3.70" shape="141.49,-1.85 246.00,-1.85"/>
    </edge>
    <edge id="down" from="n_exit" to="n_down" priority="10">
        <lane id="down_0" index="0" speed="29.06" length="150.00" width="3.70" shape="503.00,-20.35 653.00,-20.35"/>
        <lane id="down_1" index="1" speed="29.06" length="150.00" width="3.70" shape="503.00,-16.65 653.00,-16.65"/>
        <lane id="down_2" index="2" speed="29.06" length="150.00" width="3.70" shape="503.00,-12.95 653.00,-12.95"/>
        <lane id="down_3" index="3" speed="29.06" length="150.00" width="3.70" shape="503.00,-9.25 653.00,-9.25"/>
        <lane id="down_4" index="4" speed="29.06" length="150.00" width="3.70" shape="503.00,-5.55 653.00,-5.55"/>
        <lane id="down_5" index="5" speed="29.06" length="150.00" width="3.70" shape="503.00,-1.85 653.00,-1.85"/>
    </edge>
    <edge id="main1" from="n_entry" to="n_gore" priority="10">
        <lane id="main1_0" index="0" speed="29.06" length="138.49" width="3.70" shape="0.00,-20.35 138.49,-20.35"/>
        <lane id="main1_1" index="1" speed="29.06" length="138.49" width="3.70" shape="0.00,-16.65 138.49,-16.65"/>
        <lane id="main1_2" index="2" speed="29.06" length="138.49" width="3.70" shape="0.00,-12.95 138.49,-12.95"/>
        <lane id="main1_3" index="3" speed="29.06" length="138.49" width="3.70" shape="0.00,-9.25 138.49,-9.25"/>
        <lane id="main1_4" index="4" speed="29.06" length="138.49" width="3.70" shape="0.00,-5.55 138.49,-5.55"/>
        <lane id="main1_5" index="5" speed="29.06" length="138.49" width="3.70" shape="0.00,-1.85 138.49,-1.85"/>
    </edge>
    <edge id="main2" from="n_drop" to="n_exit" priority="10">
        <lane id="main2_0" index="0" speed="29.06" length="249.00" width="3.70" shape="254.00,-20.35 503.00,-20.35"/>
        <lane id="main2_1" index="1" speed="29.06" length="249.00" width="3.70" shape="254.00,-16.65 503.00,-16.65"/>
        <lane id="main2_2" index="2" speed="29.06" length="249.00" width="3.70" shape="254.00,-12.95 503.00,-12.95"/>
        <lane id="main2_3" index="3" speed="29.06" length="249.00" width="3.70" shape="254.00,-9.25 503.00,-9.25"/>
        <lane id="main2_4" index="4" speed="29.06" length="249.00" width="3.70" shape="254.00,-5.55 503.00,-5.55"/>
        <lane id="main2_5" index="5" speed="29.06" length="249.00" width="3.70" shape="254.00,-1.85 503.00,-1.85"/>
    </edge>
    <edge id="ramp" from="n_ramp" to="n_gore" priority="5" shape="-250.00,-37.00 0.00,-27.00 140.00,-22.20">
        <lane id="ramp_0" index="0" speed="20.00" length="388.69" width="3.70" shape="-249.93,-38.85 0.07,-28.85 138.49,-24.10"/>
    </edge>
    <edge id="up" from="n_up" to="n_entry" priority="10">
        <lane id="up_0" index="0" speed="29.06" length="250.00" width="3.70" shape="-250.00,-20.35 0.00,-20.35"/>
        <lane id="up_1" index="1" speed="29.06" length="250.00" width="3.70" shape="-250.00,-16.65 0.00,-16.65"/>
        <lane id="up_2" index="2" speed="29.06" length="250.00" width="3.70" shape="-250.00,-12.95 0.00,-12.95"/>
        <lane id="up_3" index="3" speed="29.06" length="250.00" width="3.70" shape="-250.00,-9.25 0.00,-9.25"/>
        <lane id="up_4" index="4" speed="29.06" length="250.00" width="3.70" shape="-250.00,-5.55 0.00,-5.55"/>
        <lane id="up_5" index="5" speed="29.06" length="250.00" width="3.70" shape="-250.00,-1.85 0.00,-1.85"/>
    </edge>

    <junction id="n_down" type="dead_end" x="653.00" y="0.00" incLanes="down_0 down_1 down_2 down_3 down_4 down_5" intLanes="" shape="653.00,-22.20 653.00,0.00"/>
    <junction id="n_drop" type="priority" x="250.00" y="0.00" incLanes="aux_0 aux_1 aux_2 aux_3 aux_4 aux_5 aux_6" intLanes=":n_drop_0_0 :n_drop_0_1 :n_drop_0_2 :n_drop_0_3 :n_drop_0_4 :n_drop_0_5" shape="254.00,0.00 254.00,-22.20 250.95,-23.16 249.05,-24.94 247.82,-25.63 246.00,-25.90 246.00,0.00">
        <request index="0" response="000000" foes="000000" cont="0"/>
        <request index="1" response="000000" foes="000000" cont="0"/>
        <request index="2" response="000000" foes="000000" cont="0"/>
        <request index="3" response="000000" foes="000000" cont="0"/>
        <request index="4" response="000000" foes="000000" cont="0"/>
        <request index="5" response="000000" foes="000000" cont="0"/>
    </junction>
    <junction id="n_entry" type="priority" x="0.00" y="0.00" incLanes="up_0 up_1 up_2 up_3 up_4 up_5" intLanes=":n_entry_0_0 :n_entry_0_1 :n_entry_0_2 :n_entry_0_3 :n_entry_0_4 :n_entry_0_5" shape="0.00,0.00 0.00,-22.20 0.00,0.00">
        <request index="0" response="000000" foes="000000" cont="0"/>
        <request index="1" response="000000" foes="000000" cont="0"/>
        <request index="2" response="000000" foes="000000" cont="0"/>
        <request index="3" response="000000" foes="000000" cont="0"/>
        <request index="4" response="000000" foes="000000" cont="0"/>
        <request index="5" response="000000" foes="000000" cont="0"/>
    </junction>
    <junction id="n_exit" type="priority" x="503.00" y="0.00" incLanes="main2_0 main2_1 main2_2 main2_3 main2_4 main2_5" intLanes=":n_exit_0_0 :n_exit_0_1 :n_exit_0_2 :n_exit_0_3 :n_exit_0_4 :n_exit_0_5" shape="503.00,0.00 503.00,-22.20 503.00,0.00">
        <request index="0" response="000000" foes="000000" cont="0"/>
        <request index="1" response="000000" foes="000000" cont="0"/>
        <request index="2" response="000000" foes="000000" cont="0"/>
        <request index="3" response="000000" foes="000000" cont="0"/>
        <request index="4" response="000000" foes="000000" cont="0"/>
        <request index="5" response="000000" foes="000000" cont="0"/>
    </junction>
    <junction id="n_gore" type="priority" x="140.00" y="0.00" incLanes="ramp_0 main1_0 main1_1 main1_2 main1_3 main1_4 main1_5" intLanes=":n_gore_0_0 :n_gore_1_0 :n_gore_1_1 :n_gore_1_2 :n_gore_1_3 :n_gore_1_4 :n_gore_1_5" shape="141.49,0.00 141.49,-25.90 138.49,-25.95 138.49,0.00">
        <request index="0" response="0000000" foes="0000000" cont="0"/>
        <request index="1" response="0000000" foes="0000000" cont="0"/>
        <request index="2" response="0000000" foes="0000000" cont="0"/>
        <request index="3" response="0000000" foes="0000000" cont="0"/>
        <request index="4" response="0000000" foes="0000000" cont="0"/>
        <request index="5" response="0000000" foes="0000000" cont="0"/>
        <request index="6" response="0000000" foes="0000000" cont="0"/>
    </junction>
    <junction id="n_ramp" type="dead_end" x="-250.00" y="-37.00" incLanes="" intLanes="" shape="-250.00,-37.00 -249.85,-40.70"/>
    <junction id="n_up" type="dead_end" x="-250.00" y="0.00" incLanes="" intLanes="" shape="-250.00,0.00 -250.00,-22.20"/>

    <connection from="aux" to="main2" fromLane="1" toLane="0" via=":n_drop_0_0" dir="s" state="M"/>
    <connection from="aux" to="main2" fromLane="2" toLane="1" via=":n_drop_0_1" dir="s" state="M"/>
    <connection from="aux" to="main2" fromLane="3" toLane="2" via=":n_drop_0_2" dir="s" state="M"/>
    <connection from="aux" to="main2" fromLane="4" toLane="3" via=":n_drop_0_3" dir="s" state="M"/>
    <connection from="aux" to="main2" fromLane="5" toLane="4" via=":n_drop_0_4" dir="s" state="M"/>
    <connection from="aux" to="main2" fromLane="6" toLane="5" via=":n_drop_0_5" dir="s" state="M"/>
    <connection from="main1" to="aux" fromLane="0" toLane="1" via=":n_gore_1_0" dir="s" state="M"/>
    <connection from="main1" to="aux" fromLane="1" toLane="2" via=":n_gore_1_1" dir="s" state="M"/>
    <connection from="main1" to="aux" fromLane="2" toLane="3" via=":n_gore_1_2" dir="s" state="M"/>
    <connection from="main1" to="aux" fromLane="3" toLane="4" via=":n_gore_1_3" dir="s" state="M"/>
    <connection from="main1" to="aux" fromLane="4" toLane="5" via=":n_gore_1_4" dir="s" state="M"/>
    <connection from="main1" to="aux" fromLane="5" toLane="6" via=":n_gore_1_5" dir="s" state="M"/>
    <connection from="main2" to="down" fromLane="0" toLane="0" via=":n_exit_0_0" dir="s" state="M"/>
    <connection from="main2" to="down" fromLane="1" toLane="1" via=":n_exit_0_1" dir="s" state="M"/>
    <connection from="main2" to="down" fromLane="2" toLane="2" via=":n_exit_0_2" dir="s" state="M"/>
    <connection from="main2" to="down" fromLane="3" toLane="3" via=":n_exit_0_3" dir="s" state="M"/>
    <connection from="main2" to="down" fromLane="4" toLane="4" via=":n_exit_0_4" dir="s" state="M"/>
    <connection from="main2" to="down" fromLane="5" toLane="5" via=":n_exit_0_5" dir="s" state="M"/>
    <connection from="ramp" to="aux" fromLane="0" toLane="0" via=":n_gore_0_0" dir="s" state="M"/>
    <connection from="up" to="main1" fromLane="0" toLane="0" via=":n_entry_0_0" dir="s" state="M"/>
    <connection from="up" to="main1" fromLane="1" toLane="1" via=":n_entry_0_1" dir="s" state="M"/>
    <connection from="up" to="main1" fromLane="2" toLane="2" via=":n_entry_0_2" dir="s" state="M"/>
    <connection from="up" to="main1" fromLane="3" toLane="3" via=":n_entry_0_3" dir="s" state="M"/>
    <connection from="up" to="main1" fromLane="4" toLane="4" via=":n_entry_0_4" dir="s" state="M"/>
    <connection from="up" to="main1" fromLane="5" toLane="5" via=":n_entry_0_5" dir="s" state="M"/>

    <connection from=":n_drop_0" to="main2" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":n_drop_0" to="main2" fromLane="1" toLane="1" dir="s" state="M"/>
    <connection from=":n_drop_0" to="main2" fromLane="2" toLane="2" dir="s" state="M"/>
    <connection from=":n_drop_0" to="main2" fromLane="3" toLane="3" dir="s" state="M"/>
    <connection from=":n_drop_0" to="main2" fromLane="4" toLane="4" dir="s" state="M"/>
    <connection from=":n_drop_0" to="main2" fromLane="5" toLane="5" dir="s" state="M"/>
    <connection from=":n_entry_0" to="main1" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":n_entry_0" to="main1" fromLane="1" toLane="1" dir="s" state="M"/>
    <connection from=":n_entry_0" to="main1" fromLane="2" toLane="2" dir="s" state="M"/>
    <connection from=":n_entry_0" to="main1" fromLane="3" toLane="3" dir="s" state="M"/>
    <connection from=":n_entry_0" to="main1" fromLane="4" toLane="4" dir="s" state="M"/>
    <connection from=":n_entry_0" to="main1" fromLane="5" toLane="5" dir="s" state="M"/>
    <connection from=":n_exit_0" to="down" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":n_exit_0" to="down" fromLane="1" toLane="1" dir="s" state="M"/>
    <connection from=":n_exit_0" to="down" fromLane="2" toLane="2" dir="s" state="M"/>
    <connection from=":n_exit_0" to="down" fromLane="3" toLane="3" dir="s" state="M"/>
    <connection from=":n_exit_0" to="down" fromLane="4" toLane="4" dir="s" state="M"/>
    <connection from=":n_exit_0" to="down" fromLane="5" toLane="5" dir="s" state="M"/>
    <connection from=":n_gore_0" to="aux" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":n_gore_1" to="aux" fromLane="0" toLane="1" dir="s" state="M"/>
    <connection from=":n_gore_1" to="aux" fromLane="1" toLane="2" dir="s" state="M"/>
    <connection from=":n_gore_1" to="aux" fromLane="2" toLane="3" dir="s" state="M"/>
    <connection from=":n_gore_1" to="aux" fromLane="3" toLane="4" dir="s" state="M"/>
    <connection from=":n_gore_1" to="aux" fromLane="4" toLane="5" dir="s" state="M"/>
    <connection from=":n_gore_1" to="aux" fromLane="5" toLane="6" dir="s" state="M"/>

</net>
