"""Candidate presets, in the order written down (c1-c3: 13:15 UTC, before any run; c4, c5: 16:24 UTC,
addendum 2 of the selection rule, before any run of theirs; c6, c7: addendum 4, 19:17 UTC)."""

CANDIDATES = {
    "c1": dict(robot_policy="ttc", robot_speed=0.8, yield_fraction=0.6, robot_repulsion=4.0,
               robot_repulsion_range=0.6, robot_fov_weight=0.1),
    "c2": dict(robot_policy="ttc", robot_speed=0.6, robot_max_accel=0.5, robot_clearance=0.6, robot_horizon=4.0,
               yield_fraction=0.8, robot_repulsion=6.0, robot_repulsion_range=0.8, robot_fov_weight=0.1,
               yield_slowdown=0.3),
    "c3": dict(robot_policy="ttc", robot_speed=1.0, robot_max_accel=1.0, yield_fraction=0.5, robot_repulsion=4.0,
               robot_repulsion_range=0.6, robot_fov_weight=0.1, noise=0.2),
}
# addendum 2: c2 with a slowly accelerating robot (a speed profile visible in its history) / a finer steering fan
CANDIDATES["c4"] = {**CANDIDATES["c2"], "robot_max_accel": 0.25}
CANDIDATES["c5"] = {**CANDIDATES["c2"], "robot_headings": 32}
# addendum 4: a route-following service robot (pure pursuit on a circular route, differential drive, a safety
# field that slows and stops it for people ahead) among c2's pedestrians (who react to it as in c2)
_PEOPLE = {k: v for k, v in CANDIDATES["c2"].items() if k.startswith(("yield", "robot_repulsion", "robot_fov"))}
CANDIDATES["c6"] = dict(robot_policy="route", robot_speed=0.8, robot_max_accel=0.5, robot_clearance=0.3,
                        route_radius_min=2.5, route_radius_max=5.0, route_lookahead=1.0, robot_max_turn_rate=1.0,
                        robot_slow_distance=2.0, robot_stop_distance=0.5, **_PEOPLE)
CANDIDATES["c7"] = {**CANDIDATES["c6"], "route_radius_min": 2.0, "route_radius_max": 3.5}
