"""rangeloc_sim: the world (vehicle, target, range sensor) and the MAVLink SITL stub.

Never imports rangeloc_mav: it is an independent check of the app.
"""
