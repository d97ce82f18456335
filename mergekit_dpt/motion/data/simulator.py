"""A built-in crowd simulator: a robot ego moves through an area among pedestrians (social-force model).

Vectorised over episodes with numpy and deterministic by seed, so every command runs on a fresh
machine without downloads. People enter at an edge of a square area and walk to a point on the
opposite edge, where they leave and a new person enters (a new ``generation`` of that slot, so a
track never jumps). Each agent is pulled towards its goal at its preferred speed (relaxation time
``relax``), pushed away from the others by an exponential, field-of-view weighted repulsion (Helbing
& Molnar 1995) and, with ``walls``, off the two long walls of a corridor (then people enter at its
two open ends only: a bidirectional flow; without walls, flows cross from all four edges). Pairs of
pedestrians walk together (shared goal, a spring that keeps them close). Agent 0 is the robot; its
future is the expert plan. Three regimes (:data:`PRESETS`):

* ``social`` (the defaults of :class:`CrowdSimConfig`): the robot is steered by the pedestrians'
  social-force model at its own preferred speed, and people treat it as one of them;
* ``robot``: a service robot that patrols a circular route (:mod:`mergekit_dpt.motion.data.route`: pure
  pursuit, a differential-drive base with a bounded turn rate, a safety field that slows and stops it for
  people ahead; it never swerves), so its future curves with a turn rate seen in its past;
* ``robot-ttc``: the robot has a controller of its own (:mod:`mergekit_dpt.motion.data.robot`: goal-directed,
  a trapezoidal speed profile, time-to-collision avoidance with a clearance it keeps, no cohesion, no
  random force).

With either controller, people react to the robot differently from how they react to each other: a
``yield_fraction`` of them are pushed away from it more strongly and further (anisotropically, mostly
when it is ahead) and slow down when it comes towards them; the others treat it as a pedestrian.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.motion.data.robot import robot_acceleration
from mergekit_dpt.motion.data.route import RouteRobot
from mergekit_dpt.motion.data.samples import OBS_LEN, SEQ_LEN, MotionSamples, concat

ROBOT_POLICIES = ("social", "ttc", "route")


@dataclass(frozen=True)
class CrowdSimConfig:
    n_pedestrians: int = 16  # pedestrians in the area at any time (plus the robot)
    room: float = 16.0  # side of the square area, centred on the origin (m)
    walls: bool = True  # a corridor: walls at y = +-room/2 repel, people enter at x = +-room/2
    group_fraction: float = 0.4  # share of pedestrians walking in pairs
    steps: int = 45  # recorded steps per episode
    warmup: int = 10  # steps simulated before recording starts
    dt: float = 0.4  # recorded step (s)
    substeps: int = 4  # integration substeps per recorded step
    ped_speed: float = 1.2  # mean preferred pedestrian speed (m/s)
    ped_speed_std: float = 0.2
    robot_speed: float = 1.0  # the robot's preferred speed (m/s)
    relax: float = 0.5  # relaxation time towards the desired velocity (s)
    repulsion: float = 2.1  # strength of agent-agent repulsion (m/s^2)
    repulsion_range: float = 0.3  # its length scale (m)
    agent_radius: float = 0.3  # of every agent (m)
    fov_weight: float = 0.35  # weight of agents behind, relative to 1 in front
    wall_repulsion: float = 3.0  # (m/s^2)
    wall_range: float = 0.2  # (m)
    cohesion: float = 1.0  # spring constant pulling a pair together (1/s^2)
    pair_distance: float = 0.8  # rest distance of a pair (m)
    noise: float = 0.1  # std of a random force (m/s^2)
    goal_tolerance: float = 0.5  # a goal counts as reached within this distance (m)
    stride: int = 2  # steps between the starts of consecutive sample windows
    # the robot's controller -------------------------------------------------------------------------------
    robot_policy: str = "social"  # "social": the pedestrians' model; "ttc": its own controller (module robot);
    #   "route": a differential-drive robot tracking a circular route by pure pursuit (module route)
    robot_max_accel: float = 1.0  # ttc: acceleration / braking limit and speed profile (m/s^2; service robots
    #   such as JackRabbot or a Pepper stay within about 0.5-1.5)
    robot_relax: float = 0.3  # ttc: time to reach the chosen velocity (s)
    robot_clearance: float = 0.4  # ttc: free gap it keeps between its body and a person's (m)
    robot_horizon: float = 3.0  # ttc: time-to-collision horizon tau (s; ORCA's tau, van den Berg et al. 2011)
    robot_ttc_weight: float = 2.0  # ttc: weight of the collision cost against leaving the preferred velocity
    robot_headings: int = 16  # ttc: candidate headings (x 3 speeds, + standing still)
    robot_max_turn: float = 180.0  # ttc: candidate headings lie within this angle of the goal direction (deg)
    # route: also robot_speed (cruise), robot_max_accel, robot_clearance (half the warning strip beyond 2 r)
    route_radius_min: float = 2.5  # route: the circular route's radius is drawn from [min, max] (m)
    route_radius_max: float = 5.0  # route: (at most room / 2 - 1: the route stays inside the area)
    route_lookahead: float = 1.0  # route: pure-pursuit lookahead distance along the route (m; Coulter 1992)
    robot_max_turn_rate: float = 1.0  # route: angular velocity limit of the differential-drive base (rad/s)
    robot_slow_distance: float = 2.0  # route: warning field: slows down for a person this close ahead (m, gap)
    robot_stop_distance: float = 0.5  # route: protective field: stands still at this gap (m; ISO 3691-4)
    # how pedestrians react to the robot ---------------------------------------------------------------------
    yield_fraction: float = 0.0  # share of pedestrians who give the robot way (the others treat it as a person)
    robot_repulsion: float = 2.1  # yielders: strength of the robot's repulsion (m/s^2)
    robot_repulsion_range: float = 0.3  # yielders: its length scale (m; people keep more room from robots,
    #   e.g. Pacchierotti et al. 2006 measured passing distances of 0.4-1 m)
    robot_fov_weight: float = 0.35  # yielders: weight of a robot behind them, relative to 1 ahead (anisotropy)
    yield_distance: float = 3.0  # yielders slow down when the robot is ahead and closer than this (m)
    yield_slowdown: float = 0.5  # ... to this share of their preferred speed

    def __post_init__(self) -> None:
        if self.robot_policy not in ROBOT_POLICIES:
            raise ParameterError(f"robot_policy={self.robot_policy!r}: choose one of {ROBOT_POLICIES}")
        if not 0.0 <= self.yield_fraction <= 1.0 or not 0.0 < self.yield_slowdown <= 1.0:
            raise ParameterError("yield_fraction must lie in [0, 1] and yield_slowdown in (0, 1]")
        if min(self.robot_max_accel, self.robot_relax, self.robot_horizon, self.robot_repulsion_range) <= 0 \
                or self.robot_headings < 1 or self.robot_clearance < 0:
            raise ParameterError("robot_max_accel, robot_relax, robot_horizon and robot_repulsion_range must be "
                                 "positive, robot_headings >= 1 and robot_clearance >= 0")
        if not 0 < self.route_radius_min <= self.route_radius_max <= self.room / 2 - 1 \
                or min(self.route_lookahead, self.robot_max_turn_rate) <= 0 \
                or not 0 <= self.robot_stop_distance < self.robot_slow_distance:
            raise ParameterError("route needs 0 < route_radius_min <= route_radius_max <= room / 2 - 1, a positive "
                                 "route_lookahead and robot_max_turn_rate, 0 <= robot_stop_distance < "
                                 "robot_slow_distance")
        if self.n_pedestrians < 1 or self.steps < SEQ_LEN or self.substeps < 1 or self.stride < 1:
            raise ParameterError(
                f"simulator needs n_pedestrians >= 1, steps >= {SEQ_LEN}, substeps >= 1, stride >= 1"
            )
        if not 0.0 <= self.group_fraction <= 1.0:
            raise ParameterError(f"group_fraction={self.group_fraction} must lie in [0, 1]")
        if self.room < 6.0:
            raise ParameterError(f"room={self.room} m is too small (at least 6 m)")

    @property
    def windows_per_episode(self) -> int:
        return (self.steps - SEQ_LEN) // self.stride + 1


_YIELDING: dict[str, Any] = dict(  # most people give the robot way (issue 17)
    yield_fraction=0.8, robot_repulsion=6.0, robot_repulsion_range=0.8, robot_fov_weight=0.1, yield_slowdown=0.3)
PRESETS: dict[str, CrowdSimConfig] = {
    "social": CrowdSimConfig(),  # the robot is one more social-force walker (the behaviour before issue 17)
    "robot": CrowdSimConfig(  # a service robot patrolling a circular route by pure pursuit that stops for
        #   people ahead, most people give it way: chosen among candidates written down before any run, on the
        #   validation split (issue 17, addendum 4: candidate c6)
        robot_policy="route", robot_speed=0.8, robot_max_accel=0.5, robot_clearance=0.3, route_radius_min=2.5,
        route_radius_max=5.0, route_lookahead=1.0, robot_max_turn_rate=1.0, robot_slow_distance=2.0,
        robot_stop_distance=0.5, **_YIELDING),
    "robot-ttc": CrowdSimConfig(  # a slow goal-directed robot with time-to-collision avoidance (the "robot"
        #   preset of issue 17's rounds 1-3, candidate c2)
        robot_policy="ttc", robot_speed=0.6, robot_max_accel=0.5, robot_clearance=0.6, robot_horizon=4.0,
        **_YIELDING),
}


def sim_preset(name: str, **changes: Any) -> CrowdSimConfig:
    """The simulator preset ``name`` (one of :data:`PRESETS`) with ``changes`` applied."""
    if name not in PRESETS:
        raise ParameterError(f"unknown simulator preset {name!r}; choose one of {sorted(PRESETS)}")
    return replace(PRESETS[name], **changes)


class _Crowd:
    """The state of E episodes of M agents (agent 0 = the robot)."""

    def __init__(self, cfg: CrowdSimConfig, n_episodes: int, rng: np.random.Generator) -> None:
        self.cfg, self.rng = cfg, rng
        E, M = n_episodes, cfg.n_pedestrians + 1
        n_pairs = int(cfg.n_pedestrians * cfg.group_fraction) // 2
        self.leader = np.arange(M)  # a pair (1 + 2k, 2 + 2k) shares the goal of its leader 1 + 2k
        self.partner = np.arange(M)
        for k in range(n_pairs):
            a, b = 1 + 2 * k, 2 + 2 * k
            self.leader[b], self.partner[a], self.partner[b] = a, b, a
        self.follower = self.leader != np.arange(M)
        self.yields = np.zeros((E, M), bool)  # (E, M): gives the robot way (no draw without yielders)
        if cfg.yield_fraction > 0:
            self.yields[:, 1:] = rng.random((E, M - 1)) < cfg.yield_fraction
        speed = rng.normal(cfg.ped_speed, cfg.ped_speed_std, (E, M)).clip(0.5, 2.0)
        speed[:, 0] = cfg.robot_speed
        self.v0 = speed[:, self.leader]  # a pair walks at its leader's speed
        self.pos = self._initial_positions(E, M)
        self.vel = np.zeros((E, M, 2))
        self.goal = self._spawn(E, M)[1]
        self.route = RouteRobot(cfg, E, rng) if cfg.robot_policy == "route" else None
        if self.route is not None:  # the robot starts on its route at cruise speed
            self.pos[:, 0], self.vel[:, 0] = self.route.start_position(), self.route.velocity()
        self.gen = np.zeros((E, M), np.int64)  # bumped whenever a slot's person leaves and a new one enters

    def _initial_positions(self, E: int, M: int) -> np.ndarray:
        """Distinct cells of a 1.5 m grid, followers placed next to their leader."""
        half = self.cfg.room / 2 - 1.0
        ticks = np.arange(-half, half + 1e-9, 1.5)
        grid = np.stack(np.meshgrid(ticks, ticks), -1).reshape(-1, 2)  # (G, 2)
        if len(grid) < M:
            raise ParameterError(f"room={self.cfg.room} m is too small for {M} agents")
        cells = np.argsort(self.rng.random((E, len(grid))), axis=1)[:, :M]  # (E, M)
        pos = grid[cells] + self.rng.uniform(-0.3, 0.3, (E, M, 2))
        return self._place_followers(pos)

    def _place_followers(self, pos: np.ndarray) -> np.ndarray:
        E, M = pos.shape[:2]
        angle = self.rng.uniform(0, 2 * np.pi, (E, M))
        offset = self.cfg.pair_distance * np.stack([np.cos(angle), np.sin(angle)], -1)
        f = self.follower
        pos[:, f] = pos[:, self.leader[f]] + offset[:, f]
        return pos

    def _spawn(self, E: int, M: int) -> tuple[np.ndarray, np.ndarray]:
        """Entry points on an edge and goals on the opposite edge, (E, M, 2) each."""
        half = self.cfg.room / 2
        axis = np.zeros((E, M), np.int64) if self.cfg.walls else self.rng.integers(0, 2, (E, M))
        side = self.rng.choice([-1.0, 1.0], (E, M))
        start = self.rng.uniform(-half + 1, half - 1, (E, M, 2))
        goal = self.rng.uniform(-half + 1, half - 1, (E, M, 2))
        np.put_along_axis(start, axis[..., None], (side * (half - 0.3))[..., None], 2)
        np.put_along_axis(goal, axis[..., None], (-side * half)[..., None], 2)
        return self._place_followers(start[:, self.leader]), goal[:, self.leader]

    def step(self, h: float) -> None:
        cfg = self.cfg
        done = np.linalg.norm(self.goal - self.pos, axis=-1) < cfg.goal_tolerance  # (E, M)
        done |= (np.abs(self.pos) > cfg.room / 2 + 0.5).any(axis=-1)
        done = (done | done[:, self.partner])[:, self.leader]
        if self.route is not None:
            done[:, 0] = False  # the robot patrols its route for the whole episode
        if done.any():  # the person leaves; a new one enters at an edge
            start, goal = self._spawn(*done.shape)
            self.pos = np.where(done[..., None], start, self.pos)
            self.goal = np.where(done[..., None], goal, self.goal)
            heading = (goal - start) / np.linalg.norm(goal - start, axis=-1, keepdims=True)
            self.vel = np.where(done[..., None], self.v0[..., None] * heading, self.vel)
            self.gen += done
        force = self._forces()
        if cfg.robot_policy == "ttc":
            force[:, 0] = self._add_walls(robot_acceleration(cfg, self.pos, self.vel, self.goal[:, 0])[:, None],
                                          self.pos[:, :1])[:, 0]
        self.vel = self.vel + h * force
        speed = np.linalg.norm(self.vel, axis=-1, keepdims=True)
        cap = 1.3 * self.v0[..., None]
        self.vel = np.where(speed > cap, self.vel * cap / np.maximum(speed, 1e-9), self.vel)
        if self.route is not None:  # unicycle kinematics replace the force model for the robot
            self.vel[:, 0] = self.route.step(self.pos, h)
        self.pos = self.pos + h * self.vel

    def _forces(self) -> np.ndarray:
        cfg, p = self.cfg, self.pos
        to_goal = self.goal - p
        e = to_goal / np.maximum(np.linalg.norm(to_goal, axis=-1, keepdims=True), 1e-6)  # (E, M, 2)
        force = (self._desired_speed(e)[..., None] * e - self.vel) / cfg.relax
        diff = p[:, :, None] - p[:, None]  # (E, M, M, 2): from agent j to agent i
        dist = np.linalg.norm(diff, axis=-1)  # (E, M, M)
        np.einsum("eii->ei", dist)[:] = np.inf  # no self-interaction
        n = diff / np.maximum(dist, 1e-6)[..., None]
        mag = cfg.repulsion * np.exp((2 * cfg.agent_radius - dist) / cfg.repulsion_range)
        cos_phi = -np.einsum("eijc,eic->eij", n, e)  # 1 when j lies straight ahead of i
        w = cfg.fov_weight + (1 - cfg.fov_weight) * (1 + cos_phi) / 2
        if self.yields.any():  # yielders feel the robot (column 0) with its own strength, range and anisotropy
            d0 = dist[:, :, 0]
            mag_r = cfg.robot_repulsion * np.exp((2 * cfg.agent_radius - d0) / cfg.robot_repulsion_range)
            w_r = cfg.robot_fov_weight + (1 - cfg.robot_fov_weight) * (1 + cos_phi[:, :, 0]) / 2
            mag[:, :, 0] = np.where(self.yields, mag_r, mag[:, :, 0])
            w[:, :, 0] = np.where(self.yields, w_r, w[:, :, 0])
        force += np.einsum("eij,eijc->eic", mag * w, n)
        self._add_walls(force, p)
        to_partner = p[:, self.partner] - p  # zero for single walkers
        d = np.linalg.norm(to_partner, axis=-1, keepdims=True)
        stretch = np.maximum(d - cfg.pair_distance, 0.0)
        force += cfg.cohesion * stretch * to_partner / np.maximum(d, 1e-6)
        noise = self.rng.normal(0.0, cfg.noise, p.shape)
        if cfg.robot_policy != "social":
            noise[:, 0] = 0.0  # the robot's own controller replaces row 0 (no random force)
        return np.asarray(force + noise)

    def _add_walls(self, force: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Adds to ``force`` (E, m, 2), in place, the push of the walls at y = +-room/2 on agents at ``p``."""
        cfg = self.cfg
        if cfg.walls:  # the walls at y = +-room/2 push towards the centre line
            for sign in (-1.0, 1.0):
                gap = np.maximum(cfg.room / 2 - sign * p[..., 1], 1e-3)  # (E, m)
                force[..., 1] -= sign * cfg.wall_repulsion * np.exp((cfg.agent_radius - gap) / cfg.wall_range)
        return force

    def _desired_speed(self, e: np.ndarray) -> np.ndarray:
        """(E, M): the preferred speed, lowered for yielders with the robot ahead and coming closer."""
        if not self.yields.any():
            return self.v0
        cfg = self.cfg
        rel = self.pos[:, :1] - self.pos  # (E, M, 2): towards the robot
        d = np.linalg.norm(rel, axis=-1)
        ahead = np.einsum("emc,emc->em", rel, e) > 0.5 * d  # within 60 degrees of the heading
        closing = np.einsum("emc,emc->em", rel, self.vel - self.vel[:, :1]) > 0
        slow = self.yields & ahead & closing & (d < cfg.yield_distance)
        return np.asarray(np.where(slow, cfg.yield_slowdown * self.v0, self.v0))


def simulate(cfg: CrowdSimConfig, n_episodes: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Positions (E, steps, M, 2) and generations (E, steps, M) of ``n_episodes`` episodes; agent 0 is the
    robot. A slot holds one person while its generation stays the same."""
    crowd = _Crowd(cfg, n_episodes, rng)
    h = cfg.dt / cfg.substeps
    M = cfg.n_pedestrians + 1
    pos = np.empty((n_episodes, cfg.steps, M, 2), np.float32)
    gen = np.empty((n_episodes, cfg.steps, M), np.int64)
    for t in range(cfg.warmup + cfg.steps):
        for _ in range(cfg.substeps):
            crowd.step(h)
        if t >= cfg.warmup:
            pos[:, t - cfg.warmup], gen[:, t - cfg.warmup] = crowd.pos, crowd.gen
    return pos, gen


def simulate_samples(
    n_samples: int,
    seed: int,
    cfg: CrowdSimConfig | None = None,
    radius: float = 6.0,
    max_neighbours: int = 16,
) -> MotionSamples:
    """``n_samples`` robot-ego samples (9 observed + 12 future steps) from fresh episodes.

    A window counts if the robot is the same person for all its steps; neighbours are the people
    present at every observed step within ``radius`` of the robot while observed, nearest first.
    """
    cfg = cfg or CrowdSimConfig()
    if n_samples < 1:
        raise ParameterError(f"n_samples must be positive, got {n_samples}")
    rng = np.random.default_rng(seed)
    parts: list[MotionSamples] = []
    total, episodes = 0, 0
    per_episode = 0.5 * cfg.windows_per_episode  # a first guess of the windows an episode yields
    while total < n_samples:
        n_ep = max(8, int(1.15 * (n_samples - total) / max(per_episode, 0.5)) + 1)
        part = _windows(*simulate(cfg, n_ep, rng), cfg, radius, max_neighbours, episodes)
        per_episode = len(part) / n_ep
        parts.append(part)
        total, episodes = total + len(part), episodes + n_ep
    out = parts[0] if len(parts) == 1 else concat(parts)
    return out.subset(np.arange(n_samples))


def _windows(pos: np.ndarray, gen: np.ndarray, cfg: CrowdSimConfig, radius: float, max_neighbours: int,
             first_episode: int) -> MotionSamples:
    starts = np.arange(cfg.windows_per_episode) * cfg.stride
    steps = starts[:, None] + np.arange(SEQ_LEN)  # (W, T)
    win, g = pos[:, steps], gen[:, steps]  # (E, W, T, M, 2), (E, W, T, M)
    E, W = win.shape[:2]
    win, g = win.reshape(E * W, *win.shape[2:]), g.reshape(E * W, *g.shape[2:])  # (S, T, M, ...)
    same = g == g[:, OBS_LEN - 1 : OBS_LEN]  # (S, T, M): the person seen at the last observed step
    keep = same[:, :, 0].all(axis=1)  # the robot is one person throughout
    win, same = win[keep], same[keep]
    ep, w = np.divmod(np.flatnonzero(keep), W)
    rel = win - win[:, OBS_LEN - 1, 0][:, None, None]  # (S, T, M, 2) robot-centred
    dist = np.linalg.norm(rel[:, :OBS_LEN], axis=-1)  # (S, To, M)
    close = (dist[:, :, 1:].min(axis=1) < radius) & same[:, :OBS_LEN, 1:].all(axis=1)  # (S, M-1)
    key = np.where(close, dist[:, -1, 1:], np.inf)
    A = 1 + min(max_neighbours, cfg.n_pedestrians)
    order = 1 + np.argsort(key, axis=1, kind="stable")[:, : A - 1]  # (S, A-1) nearest first
    agents = np.concatenate([np.zeros((len(win), 1), np.int64), order], axis=1)  # (S, A)
    ok = np.concatenate([np.ones((len(win), 1), bool), np.take_along_axis(close, order - 1, 1)], 1)
    traj = np.take_along_axis(rel, agents[:, None, :, None], axis=2).transpose(0, 2, 1, 3)  # (S, A, T, 2)
    valid = np.take_along_axis(same, agents[:, None], axis=2).transpose(0, 2, 1) & ok[:, :, None]  # (S, A, T)
    meta = np.stack([first_episode + ep, starts[w], np.zeros_like(ep)], 1).astype(np.int64)
    origin = win[:, OBS_LEN - 1, 0].astype(np.float64)
    return MotionSamples((traj * valid[..., None]).astype(np.float32), valid, origin, meta)

