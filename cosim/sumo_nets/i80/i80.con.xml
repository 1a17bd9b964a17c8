<?xml version="1.0" encoding="UTF-8"?>
<!-- Every lane-to-lane connection of the I-80 net.  An edge with explicit connections gets no others
     from netconvert, so aux_0 (NGSIM lane 7) has NO successor: a true lane drop whose drivers must
     merge left before x = 246 m.  SUMO lane index 0 is the rightmost lane. -->
<connections>
    <!-- up -> main1: straight through -->
    <connection from="up"    to="main1" fromLane="0" toLane="0"/>
    <connection from="up"    to="main1" fromLane="1" toLane="1"/>
    <connection from="up"    to="main1" fromLane="2" toLane="2"/>
    <connection from="up"    to="main1" fromLane="3" toLane="3"/>
    <connection from="up"    to="main1" fromLane="4" toLane="4"/>
    <connection from="up"    to="main1" fromLane="5" toLane="5"/>
    <!-- main1 -> aux: the mainline shifts up one index because the ramp lane becomes aux_0 -->
    <connection from="main1" to="aux"   fromLane="0" toLane="1"/>
    <connection from="main1" to="aux"   fromLane="1" toLane="2"/>
    <connection from="main1" to="aux"   fromLane="2" toLane="3"/>
    <connection from="main1" to="aux"   fromLane="3" toLane="4"/>
    <connection from="main1" to="aux"   fromLane="4" toLane="5"/>
    <connection from="main1" to="aux"   fromLane="5" toLane="6"/>
    <!-- ramp -> aux_0 (NGSIM lane 7, the auxiliary lane) -->
    <connection from="ramp"  to="aux"   fromLane="0" toLane="0"/>
    <!-- aux -> main2: lanes 1..6 continue, nothing from aux_0 (lane drop) -->
    <connection from="aux"   to="main2" fromLane="1" toLane="0"/>
    <connection from="aux"   to="main2" fromLane="2" toLane="1"/>
    <connection from="aux"   to="main2" fromLane="3" toLane="2"/>
    <connection from="aux"   to="main2" fromLane="4" toLane="3"/>
    <connection from="aux"   to="main2" fromLane="5" toLane="4"/>
    <connection from="aux"   to="main2" fromLane="6" toLane="5"/>
    <!-- main2 -> down: straight through -->
    <connection from="main2" to="down"  fromLane="0" toLane="0"/>
    <connection from="main2" to="down"  fromLane="1" toLane="1"/>
    <connection from="main2" to="down"  fromLane="2" toLane="2"/>
    <connection from="main2" to="down"  fromLane="3" toLane="3"/>
    <connection from="main2" to="down"  fromLane="4" toLane="4"/>
    <connection from="main2" to="down"  fromLane="5" toLane="5"/>
</connections>
