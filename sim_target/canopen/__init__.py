"""Virtual CANopen devices around the one plant: a CiA 408 valve, a CiA 406 encoder and
CiA 404 pressure sensors (`sim_target.canopen.node.CanopenTargetNode`)."""
