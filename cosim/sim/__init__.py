"""The simulation itself: one SUMO session with the pinned options (`sumo`), the I-80 network and its
geometry (`network`; built with netconvert by `net_build`, its lane and marking records in
`road_geometry`), the ego car's log states and kinematics (`ego`), rasters of SUMO's state (`render`),
SUMO's driver settings shared by recordings and SUMO-driven traffic (`drivers`) and the traffic providers
that move the other cars (`traffic`)."""
