"""Simulated interaction scenes from highway-env (``pip install trnet[sim]``).

Three scenarios: ``intersection`` (intersection-v0, a 4-way unsignalised crossing with priority
rules), ``roundabout`` (roundabout-v0, a two-lane ring with four entries) and ``merge``
(merge-v0, a two-lane highway with an on-ramp). Each scene is one simulated episode:

- **Rate.** The simulation is integrated at ``10 * substeps`` Hz and recorded at exactly 10 Hz
  (``dt = 0.1`` s, one record per ``substeps`` integration steps). We step the road directly
  (``road.act(); road.step(dt)``), not ``env.step``: this skips the observation and reward
  computations (about 3x faster) and ignores the env's termination and truncation, so episodes
  run as long as the window needs, crashes included.
- **Traffic.** On top of each env's own initial vehicles we place extra IDM vehicles at reset
  and keep spawning new ones at the road entries (each with a random reachable destination), and
  remove vehicles that reach the end of an exit road. Vehicles that appear or leave mid-window
  get ``valid = False`` outside their lifetime. highway-env's IDM vehicles have no right of way
  at the roundabout entries, so there we add a give-way rule (entering vehicles slow to a stop
  line while a ring vehicle approaches the merge point), and in the intersection and the
  roundabout vehicles see leaders across lane-segment ends
  (``neighbour_vehicles_connected_lanes``). Both cut crashes; some remain (highway-env's
  vehicles do crash): crashed vehicles stay in the scene, stopped, and are never targets
  (``meta["crashed"]`` lists them).
- **Ego.** The env's controlled vehicle is one of the agents (id ``ego``). By default
  (``ego="idm"``) it is replaced by an IDM vehicle with a random reachable destination, like
  the others; with ``ego="random"`` it keeps the env's meta-actions and gets a random one
  (faster / slower / lane change / idle) once per second from ``numpy.random.default_rng``:
  that ego causes a crash in 30-70% of the episodes, so it is not the default.
- **Window.** After ``warmup`` seconds of simulation, ``past + future`` steps are recorded;
  ``current_index = past - 1`` (so ``past`` counts the current step, as in Argoverse 1's 20/30).
- **Targets.** Vehicles valid over the whole window that travel at least ``min_travel`` metres
  and never crash inside it. Episodes without a target are rejected and counted in ``stats``.
- **Map.** Every lane of the road network, sampled every ``lane_spacing`` metres along its
  centre (``lane.position(s, 0)``), as ``LANE_CENTERLINE`` polylines.
- **Determinism.** Episode ``e`` of env ``name`` under ``seed`` is reset with a seed drawn from
  ``numpy.random.SeedSequence([seed, env_code, e])`` and takes all our own draws (placements,
  spawns, speeds, destinations, ego actions) from ``default_rng`` of the same sequence; the
  env's own draws come from its ``np_random``, seeded by the reset. So a scene depends only on
  ``(seed, name, e)``: the same
  seed gives identical arrays, whatever other envs or how many scenes are generated with it, and
  different seeds give independent episodes (``reset(seed=seed + e)`` would make the datasets of
  seeds 0 and 1 share all but one episode). intersection-v0 overwrites IDMVehicle *class*
  attributes at reset; we restore them before every reset so that env order never leaks.

highway-env (and gymnasium) is imported lazily: ``import trnet.data.sim`` works without it.
"""

from __future__ import annotations

import math
import os
import time
import warnings
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trnet import point_types
from trnet.data.scene import Scene, SkipReport
from trnet.progress import progress_bar

DT = 0.1  # seconds per recorded step
LaneIndex = tuple[str, str, int]


@dataclass(frozen=True)
class Traffic:
    """How one env is populated (see the module docstring)."""

    env_id: str
    code: int  # a fixed number per env, part of every episode's seed
    entries: tuple[LaneIndex, ...]  # lanes where new vehicles enter (at their start)
    exits: tuple[str, ...]  # road end nodes where vehicles leave the scene
    destinations: tuple[str, ...]  # route targets for new vehicles (a reachable one is drawn)
    populate: tuple[tuple[str, str], ...]  # roads on which extra vehicles are placed at reset
    extra_vehicles: int  # how many extra vehicles to try to place at reset
    entry_rate: float  # expected new vehicles per second per entry (if the entry is clear)
    speed: tuple[float, float]  # mean, std of a new vehicle's speed [m/s]
    min_gap: float  # no new vehicle closer than this to another one [m]
    config: dict[str, Any] = field(default_factory=dict)  # env config overrides
    # give-way rule: vehicles on these roads yield, at the road's end, to vehicles on `priority`
    give_way: tuple[tuple[str, str], ...] = ()
    priority: tuple[tuple[str, str], ...] = ()


_INTERSECTION_IN = tuple((f"o{i}", f"ir{i}", 0) for i in range(4))
_RING = (("se", "ex"), ("ex", "ee"), ("ee", "nx"), ("nx", "ne"),
         ("ne", "wx"), ("wx", "we"), ("we", "sx"), ("sx", "se"))  # fmt: skip
_ROUNDABOUT_IN = (("ser", "ses", 0), ("eer", "ees", 0), ("ner", "nes", 0), ("wer", "wes", 0))

TRAFFIC: dict[str, Traffic] = {
    "intersection": Traffic(
        env_id="intersection-v0",
        code=1,
        entries=_INTERSECTION_IN,
        exits=("o0", "o1", "o2", "o3"),
        destinations=("o0", "o1", "o2", "o3"),
        populate=tuple(lane[:2] for lane in _INTERSECTION_IN),
        extra_vehicles=4,
        entry_rate=0.15,
        speed=(8.0, 1.0),
        min_gap=15.0,
        config={"initial_vehicle_count": 10, "neighbour_vehicles_connected_lanes": True},
    ),
    "roundabout": Traffic(
        env_id="roundabout-v0",
        code=2,
        entries=_ROUNDABOUT_IN,
        exits=("exr", "sxr", "nxr", "wxr"),
        destinations=("exr", "sxr", "nxr", "wxr"),
        # not on the ring: vehicles placed there crash at the entries in about half the episodes
        populate=tuple(lane[:2] for lane in _ROUNDABOUT_IN)
        + (("ses", "se"), ("ees", "ee"), ("nes", "ne"), ("wes", "we")),
        extra_vehicles=8,
        entry_rate=0.15,
        speed=(12.0, 2.0),
        min_gap=12.0,
        give_way=(("ses", "se"), ("ees", "ee"), ("nes", "ne"), ("wes", "we")),
        priority=_RING,
        # followers see leaders on the next/previous lane segment: halves rear-end crashes
        config={"neighbour_vehicles_connected_lanes": True},
    ),
    "merge": Traffic(
        env_id="merge-v0",
        code=3,
        entries=(("a", "b", 0), ("a", "b", 1), ("j", "k", 0)),
        exits=("d",),
        destinations=("d",),
        populate=(("a", "b"), ("j", "k"), ("k", "b"), ("c", "d")),
        extra_vehicles=8,
        entry_rate=0.2,
        speed=(26.0, 2.5),
        min_gap=25.0,
    ),
}
ENV_NAMES = tuple(TRAFFIC)


def _require_highway_env() -> Any:
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import gymnasium
        import highway_env  # noqa: F401  (registers the envs)
    except ImportError as e:
        raise ImportError(
            "trnet.data.sim needs highway-env (and gymnasium): pip install 'trnet[sim]'"
        ) from e
    return gymnasium


_IDM_DEFAULTS: dict[str, Any] = {}


def _restore_vehicle_class_defaults() -> None:
    """Undo intersection-v0's writes to IDMVehicle class attributes (snapshot on first call)."""
    from highway_env.vehicle.behavior import IDMVehicle

    names = ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "TIME_WANTED", "DELTA")
    if not _IDM_DEFAULTS:
        _IDM_DEFAULTS.update({n: getattr(IDMVehicle, n) for n in names})
    for n, v in _IDM_DEFAULTS.items():
        setattr(IDMVehicle, n, v)


def episode_seeds(seed: int, name: str, episode: int) -> tuple[int, np.random.Generator]:
    """The env reset seed and the generator of all our own draws in one episode."""
    ss = np.random.SeedSequence([int(seed), TRAFFIC[name].code, int(episode)])
    reset_seed = int(ss.generate_state(1, dtype=np.uint32)[0] & 0x7FFFFFFF)
    return reset_seed, np.random.default_rng(ss)


class _Episode:
    """One env episode stepped at ``10 * substeps`` Hz with our own traffic on top."""

    def __init__(
        self, env: Any, traffic: Traffic, rng: np.random.Generator, substeps: int, ego: str
    ):
        self.env, self.traffic, self.rng, self.substeps = env, traffic, rng, substeps
        self.u = env.unwrapped
        self.road = self.u.road
        from highway_env import utils

        self.vehicle_class = utils.class_from_path(self.u.config["other_vehicles_type"])
        self.actions = list(self.u.action_type.actions_indexes.values())
        self.ids: dict[int, str] = {}
        self.keep: list[Any] = []  # hold references so that id() stays unique
        self.steps = 0
        self.random_ego = ego == "random"
        self.egos = list(self.u.controlled_vehicles)
        if not self.random_ego:
            self.egos = [self._to_idm(v) for v in self.egos]

    def _to_idm(self, v: Any) -> Any:
        """Replace the controlled vehicle ``v`` by an IDM vehicle in the same state."""
        idm = self.vehicle_class.create_from(v)
        dest = self._destination(idm.lane_index)
        if dest is not None:
            idm.plan_route_to(dest)
        idm.randomize_behavior()
        self.road.vehicles[self.road.vehicles.index(v)] = idm
        return idm

    def agent_id(self, v: Any) -> str:
        key = id(v)
        if key not in self.ids:
            self.keep.append(v)
            ego = any(v is e for e in self.egos)
            self.ids[key] = "ego" if ego else f"v{len(self.ids)}"
        return self.ids[key]

    # --- traffic -----------------------------------------------------------------------------
    def _clear(self, position: np.ndarray, gap: float) -> bool:
        return all(np.linalg.norm(v.position - position) >= gap for v in self.road.vehicles)

    def _destination(self, lane_index: LaneIndex) -> str | None:
        net = self.road.network
        ok = []
        for d in self.traffic.destinations:
            try:
                if net.shortest_path(lane_index[1], d):
                    ok.append(d)
            except KeyError:
                continue
        return ok[int(self.rng.integers(len(ok)))] if ok else None

    def _add(self, lane_index: LaneIndex, s: float) -> bool:
        lane = self.road.network.get_lane(lane_index)
        if not self._clear(lane.position(s, 0.0), self.traffic.min_gap):
            return False
        mean, std = self.traffic.speed
        speed = max(1.0, mean + std * float(self.rng.normal()))
        v = self.vehicle_class.make_on_lane(self.road, lane_index, longitudinal=s, speed=speed)
        dest = self._destination(lane_index)
        if dest is not None:
            v.plan_route_to(dest)
        v.randomize_behavior()
        self.road.vehicles.append(v)
        return True

    def populate(self) -> None:
        graph = self.road.network.graph
        for _ in range(self.traffic.extra_vehicles):
            frm, to = self.traffic.populate[int(self.rng.integers(len(self.traffic.populate)))]
            lane_id = int(self.rng.integers(len(graph[frm][to])))
            length = self.road.network.get_lane((frm, to, lane_id)).length
            s = float(self.rng.uniform(0.0, max(0.0, length - 5.0)))
            self._add((frm, to, lane_id), s)

    def spawn_and_clear(self) -> None:
        p = self.traffic.entry_rate * DT
        for entry in self.traffic.entries:
            if self.rng.uniform() < p:
                self._add(entry, float(self.rng.uniform(0.0, 3.0)))
        leaving = []
        for v in self.road.vehicles:
            if any(v is e for e in self.egos) or v.lane_index[1] not in self.traffic.exits:
                continue
            s, _ = v.lane.local_coordinates(v.position)
            if s >= v.lane.length - 5.0:
                leaving.append(v)
        for v in leaving:
            self.road.vehicles.remove(v)

    def give_way(self) -> None:
        """Slow vehicles near the end of a give-way road so they can stop 5 m before it while a
        priority vehicle is within ``4 m + 2.5 s`` of the merge point and heading to it (or
        within 6 m of it); highway-env's IDM has no notion of right of way at a roundabout."""
        rule = self.traffic
        if not rule.give_way:
            return
        prio = [v for v in self.road.vehicles if v.lane_index[:2] in rule.priority]
        for v in self.road.vehicles:
            if v.lane_index[:2] not in rule.give_way:
                if hasattr(v, "_trnet_speed"):  # left the give-way road: restore
                    v.target_speed = v._trnet_speed
                    del v._trnet_speed
                continue
            lane = v.lane
            merge = lane.position(lane.length, 0.0)
            remaining = lane.length - lane.local_coordinates(v.position)[0]
            busy = False
            for w in prio:
                gap = merge - w.position
                dist = float(np.linalg.norm(gap))
                ahead = float(np.cos(w.heading) * gap[0] + np.sin(w.heading) * gap[1]) > 0
                if dist < 6.0 or (ahead and dist < 4.0 + 2.5 * w.speed):
                    busy = True
                    break
            if not hasattr(v, "_trnet_speed"):
                v._trnet_speed = v.target_speed
            if busy and remaining < 35.0:
                v.target_speed = math.sqrt(2.0 * 3.0 * max(remaining - 5.0, 0.0))
            else:
                v.target_speed = v._trnet_speed

    # --- stepping ----------------------------------------------------------------------------
    def step(self) -> None:
        """Advance 0.1 s: a new ego action every second, ``substeps`` integration steps."""
        if self.random_ego and self.steps % 10 == 0 and self.egos:
            self.u.action_type.act(self.actions[int(self.rng.integers(len(self.actions)))])
        self.give_way()
        for _ in range(self.substeps):
            self.road.act()
            self.road.step(DT / self.substeps)
        self.spawn_and_clear()
        self.steps += 1

    def snapshot(self) -> dict[str, tuple[float, float, float, bool]]:
        return {
            self.agent_id(v): (float(v.position[0]), float(v.position[1]), float(v.heading),
                               bool(v.crashed))
            for v in self.road.vehicles
        }  # fmt: skip


def sample_lanes(network: Any, spacing: float) -> tuple[list[np.ndarray], list[str]]:
    """Every lane's centre sampled every ``spacing`` metres (both ends included): ``[P_i,2]``."""
    polylines, ids = [], []
    for (frm, to, i), lane in network.lanes_dict().items():
        n = max(2, math.ceil(lane.length / spacing) + 1)
        s = np.linspace(0.0, lane.length, n)
        pts = np.array([lane.position(float(x), 0.0) for x in s], dtype=np.float32)
        polylines.append(pts.reshape(n, 2))
        ids.append(f"{frm}-{to}-{i}")
    return polylines, ids


def _tracks(
    frames: list[dict[str, tuple[float, float, float, bool]]],
) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Frames of ``{id: (x, y, heading, crashed)}`` -> ids, ``[A,T,2]``, ``[A,T]`` x3."""
    ids: list[str] = []
    for f in frames:
        ids.extend(k for k in f if k not in ids)
    index = {k: a for a, k in enumerate(ids)}
    A, T = len(ids), len(frames)
    pos = np.zeros((A, T, 2), np.float32)
    head = np.zeros((A, T), np.float32)
    valid = np.zeros((A, T), bool)
    crashed = np.zeros((A, T), bool)
    for t, f in enumerate(frames):
        for k, (x, y, h, c) in f.items():
            a = index[k]
            pos[a, t] = (x, y)
            head[a, t] = math.atan2(math.sin(h), math.cos(h))
            valid[a, t], crashed[a, t] = True, c
    return ids, pos, head, valid, crashed


def select_targets(
    positions: np.ndarray, valid: np.ndarray, crashed: np.ndarray, min_travel: float
) -> np.ndarray:
    """Agents valid at every step, never crashed, with path length >= ``min_travel``: ``[K]``."""
    steps = np.linalg.norm(np.diff(positions, axis=1), axis=-1).sum(axis=1)  # [A]
    ok = valid.all(axis=1) & ~crashed.any(axis=1) & (steps >= min_travel)
    return np.flatnonzero(ok).astype(np.int64)


@dataclass
class SimOptions:
    """Generation settings shared by every env (see the module docstring)."""

    past: int = 20
    future: int = 30
    warmup: float = 2.0  # seconds simulated before the window starts
    substeps: int = 1  # integration steps per 0.1 s record step
    lane_spacing: float = 2.0  # metres between map points along a lane
    min_travel: float = 2.0  # metres a target must travel over the window
    ego: str = "idm"  # "idm": the controlled vehicle drives like the others; "random": actions

    def __post_init__(self) -> None:
        if self.ego not in ("idm", "random"):
            raise ValueError(f"ego: expected 'idm' or 'random', got {self.ego!r}")
        if self.past < 1 or self.future < 1:
            raise ValueError(f"past/future: expected >= 1, got {self.past}/{self.future}")
        if self.substeps < 1:
            raise ValueError(f"substeps: expected >= 1, got {self.substeps}")
        if self.lane_spacing <= 0:
            raise ValueError(f"lane_spacing: expected > 0, got {self.lane_spacing}")


def make_env(name: str, substeps: int = 1) -> Any:
    """A headless highway-env env for ``name`` (one of :data:`ENV_NAMES`)."""
    if name not in TRAFFIC:
        raise ValueError(f"env: expected one of {ENV_NAMES}, got {name!r}")
    gym = _require_highway_env()
    freq = 10 * substeps
    cfg = {"simulation_frequency": freq, "policy_frequency": 10, **TRAFFIC[name].config}
    with warnings.catch_warnings():  # "roundabout-v0 is out of date": v0 is the one we want
        warnings.simplefilter("ignore", DeprecationWarning)
        return gym.make(TRAFFIC[name].env_id, config=cfg)


def simulate_episode(
    env: Any, name: str, seed: int, episode: int, opts: SimOptions
) -> Scene | None:
    """One scene from episode ``episode`` of ``env`` (made by :func:`make_env`); ``None`` when
    it has no target."""
    import highway_env

    traffic = TRAFFIC[name]
    reset_seed, rng = episode_seeds(seed, name, episode)
    _restore_vehicle_class_defaults()
    env.reset(seed=reset_seed)
    if traffic.config.get("neighbour_vehicles_connected_lanes") and not hasattr(
        env.unwrapped.road, "neighbour_vehicles_connected_lanes"
    ):
        warnings.warn(
            f"highway-env {getattr(highway_env, '__version__', '?')} has no "
            "neighbour_vehicles_connected_lanes (tested with 1.12.1): expect more rear-end crashes",
            stacklevel=2,
        )
    ep = _Episode(env, traffic, rng, opts.substeps, opts.ego)
    ep.populate()
    for _ in range(round(opts.warmup / DT)):
        ep.step()
    frames = [ep.snapshot()]
    for _ in range(opts.past + opts.future - 1):
        ep.step()
        frames.append(ep.snapshot())
    ids, pos, head, valid, crashed = _tracks(frames)
    targets = select_targets(pos, valid, crashed, opts.min_travel)
    if targets.size == 0:
        return None
    polylines, lane_ids = sample_lanes(ep.road.network, opts.lane_spacing)
    return Scene(
        scene_id=f"sim-{name}-s{seed}-e{episode}",
        positions=pos,
        headings=head,
        valid=valid,
        agent_ids=ids,
        agent_types=["vehicle"] * len(ids),
        target_indices=targets,
        current_index=opts.past - 1,
        dt=DT,
        map_polylines=polylines,
        map_types=np.full(len(polylines), point_types.LANE_CENTERLINE, dtype=np.int64),
        city=name,
        meta={
            "source": "highway-env",
            "highway_env_version": getattr(highway_env, "__version__", "unknown"),
            "env": traffic.env_id,
            "seed": int(seed),
            "episode": int(episode),
            "reset_seed": reset_seed,
            "simulation_hz": 10 * opts.substeps,
            "warmup_s": opts.warmup,
            "ego": opts.ego,
            "lane_ids": lane_ids,
            "crashed": [ids[a] for a in np.flatnonzero(crashed.any(axis=1))],
        },
    )


def _env_schedule(scenes: int, envs: Sequence[str]) -> Iterator[str]:
    for i in range(scenes):
        yield envs[i % len(envs)]


def generate(
    scenes: int,
    seed: int = 0,
    envs: Iterable[str] = ("intersection", "roundabout", "merge"),
    past: int = 20,
    future: int = 30,
    *,
    options: SimOptions | None = None,
    progress: bool = True,
    stats: dict[str, Any] | None = None,
) -> list[Scene]:
    """``scenes`` simulated scenes, round-robin over ``envs``.

    Scene ``k`` of env ``name`` is the ``k``-th accepted episode of that env, so the scenes of one
    env do not depend on the other envs in the list. Rejected episodes (no target) are counted in
    ``stats["rejected"]``; ``stats`` also gets the wall time and per-env counts.
    """
    envs = tuple(envs)
    for name in envs:
        if name not in TRAFFIC:
            raise ValueError(f"envs: expected names from {ENV_NAMES}, got {name!r}")
    if not envs:
        raise ValueError("envs: expected at least one env name, got none")
    if scenes < 0:
        raise ValueError(f"scenes: expected >= 0, got {scenes}")
    opts = options or SimOptions()
    opts = SimOptions(**{**opts.__dict__, "past": past, "future": future})
    made: dict[str, Any] = {}
    next_episode = dict.fromkeys(envs, 0)
    rejected = dict.fromkeys(envs, 0)
    accepted = dict.fromkeys(envs, 0)
    max_rejects = 20 + scenes
    out: list[Scene] = []
    schedule = list(_env_schedule(scenes, envs))
    bar = progress_bar(schedule, desc="sim scenes", total=scenes, disable=not progress)
    t0 = time.perf_counter()
    try:
        for name in bar:
            if name not in made:
                made[name] = make_env(name, opts.substeps)
            while True:
                ep = next_episode[name]
                next_episode[name] += 1
                scene = simulate_episode(made[name], name, seed, ep, opts)
                if scene is not None:
                    break
                rejected[name] += 1
                if rejected[name] > max_rejects:
                    raise RuntimeError(
                        f"{name}: {rejected[name]} episodes in a row had no target "
                        f"(min_travel={opts.min_travel} m over {past + future} steps)"
                    )
            accepted[name] += 1
            out.append(scene)
    finally:
        bar.close()
        for env in made.values():
            env.close()
    if stats is not None:
        stats.update(
            seconds=time.perf_counter() - t0, accepted=accepted, rejected=rejected,
            scenes=len(out),
        )  # fmt: skip
    return out


def load_sim_dir(
    path: str | Path,
    past: int | None = None,
    future: int | None = None,
    limit: int | None = None,
) -> tuple[list[Scene], SkipReport]:
    """Read a dataset written by ``trnet data sim`` (the :mod:`trnet.data.store` format).

    With ``past`` / ``future``, every scene is cut to that window around its current step
    (:func:`trnet.data.batch.cut_window`); scenes with fewer recorded past or future steps are
    left out and counted as ``window_too_short``. Scenes that are not from highway-env are
    counted as ``not_sim``.
    """
    from trnet.data.batch import cut_window
    from trnet.data.store import load_scenes_dir

    loaded = load_scenes_dir(path)
    stored = loaded[0] if isinstance(loaded, tuple) else loaded  # (scenes, report) or scenes
    report = SkipReport()
    out: list[Scene] = []
    for scene in stored[:limit]:
        if scene.meta.get("source") != "highway-env":
            report.add("not_sim", scene.scene_id)
            continue
        have_past = scene.current_index + 1
        have_future = scene.num_steps - have_past
        if (past is not None and past > have_past) or (future is not None and future > have_future):
            report.add("window_too_short", scene.scene_id)
            continue
        if past is not None or future is not None:
            scene = cut_window(scene, past or have_past, have_future if future is None else future)
        out.append(scene)
    report.kept = len(out)
    return out, report
