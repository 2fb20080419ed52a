"""rangeloc_sim: the world (vehicle, target, range sensor) and the MAVLink SITL stub. Never imports rangeloc_mav."""
