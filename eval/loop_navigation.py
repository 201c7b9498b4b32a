"""The paper's real-robot "loop" experiment as a simulator stage: four goals in sequence.

Paper: the robot visits 4 goals in sequence; per goal it reports the average and variance of the
distance driven and the time taken, success within one minute and the number of human
engagements. Here `LOOP_ROUTES` fixes, per world, a start pose and four goals that close a loop,
and one repetition is one episode from a jittered start (x, y +- 0.2 m, yaw +- 10 degrees):

- Leg k is reached when the robot centre comes within `goal_radius` (default the env's xi) of
  goal k within `leg_time_s` of sim time (steps x dt). The next leg starts at once from where the
  robot stands: the goal is switched (the goal state follows the new goal), the frame stack
  continues.
- A collision ends nothing. It is one engagement: a "human" puts the robot back on the expert's
  path of that leg (`LegPaths`: the pose of the expert's precomputed path nearest to the collision
  point; among equally near path poses the latest, so a turn in place the expert made there is
  already done and the robot faces along the path). The leg's clock keeps running.
- A leg not reached in time fails and is one engagement too: the human carries the robot to that
  goal (to the expert's arrival pose there, within goal_radius of it) and the next leg starts.
- After being carried the frame stack restarts as at a reset: its older frames show the place
  the robot was taken from.
So engagements = collisions + failed legs. A leg reached after put-backs still counts as reached
in time, as on the real robot; `summarise_legs` also reports "clean" legs, reached without any
engagement, which tell a policy that follows corridors from one that is carried along.
Without `put_back` (None) nobody intervenes: a collision only halts the robot as NavEnv does and
a failed leg goes on from where the robot stands; that is how `expert_paths` records the
expert's own loop from the route's exact start.

Policies act on the batched NavEnv State (as in envs.rollout): `policy(state) -> (R, 2)`
actions. A learned policy sees only `state.obs` (wrap it with `obs_policy`); the privileged
expert (`expert_policy`) reads the pose and `state.info["leg"]`, the current leg index. A policy
with a memory of its own (the DWA planner's scans and velocity: `planner_policy`) is a
`StatefulPolicy(init(state) -> carry, act(state, carry) -> (actions, carry))`.

    paths = expert_paths(env, LOOP_ROUTES["office"])
    run = jax.jit(lambda k: run_loop(env, obs_policy(lambda o: nets.deterministic_action(p, o)),
                                     LOOP_ROUTES["office"], k, put_back=paths))
    records = jax.tree_util.tree_map(np.asarray, run(keys))
    summary = summarise_legs(records, env.dt)
"""
from __future__ import annotations

import functools
import itertools
import math
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image, ImageDraw

from envs.expert import Expert
from envs.views import top_down_map
from envs.world_catalog import load_world
from gtrl_common.atomic import write_atomic
from gtrl_common.errors import GTRLError, check

JITTER_XY = 0.2                     # metres, each of x and y
JITTER_YAW = math.radians(10.0)
JITTER_CANDIDATES = 16              # jittered starts drawn at once; the first clear one is used
_TIE_M = 1e-3                       # path poses this close to the nearest one count as equally near
_COLOURS = ((31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14),
            (23, 190, 207), (140, 86, 75), (227, 119, 194))


class LoopRoute(NamedTuple):
    """A loop: the start pose (x, y, yaw) and the goals (x, y), visited in order."""
    start: tuple
    goals: tuple


LOOP_ROUTES: dict[str, LoopRoute] = {
    # Clockwise around the west half: up the west corridor, right into the north corridor,
    # right down the middle corridor straight through the cross junction (passing the dead
    # end's mouth on the left), right along the south corridor, right back up to the start.
    "office": LoopRoute(start=(-5.3, -2.0, math.pi / 2),
                        goals=((-3.0, 4.35), (0.0, 1.5), (-2.5, -4.3), (-5.3, -2.0))),
    # Clockwise around the middle island: up the west aisle, along the north aisle past the
    # stool, down between the island and the pillar, back west along the south aisle.
    "lab": LoopRoute(start=(-5.9, -2.0, math.pi / 2),
                     goals=((-1.2, 3.0), (3.4, 0.4), (-1.2, -2.7), (-5.9, -2.0))),
}


class LegPaths(NamedTuple):
    """The expert's path of every leg, padded: `poses` (legs, L, 3) and `valid` (legs, L) mark
    the poses it drove through (from the leg's first pose to its arrival); `arrival` (legs, 3)
    is its pose when it reached each goal."""
    poses: jax.Array
    valid: jax.Array
    arrival: jax.Array


# ---------------------------------------------------------------------------------- routes
def check_route(env, route: LoopRoute) -> None:
    """GTRLError unless the start is a free pose and every goal a free point of env's world."""
    route = LoopRoute(*route)
    check(len(route.goals) >= 1, "a loop route needs at least one goal")
    for goal in route.goals:
        env.unwrapped.check_episode(route.start, goal)


def leg_step_count(leg_time_s: float, dt: float) -> int:
    """Env steps in a leg's time budget: the most whose sim time stays within leg_time_s
    (60 s at dt 0.2 s = 300; the 1e-6 absorbs float division like 60 / 0.2 = 299.99...)."""
    check(isinstance(leg_time_s, (int, float)) and math.isfinite(leg_time_s) and leg_time_s >= dt,
          f"leg_time_s must be a number of seconds >= dt = {dt}, got {leg_time_s!r}")
    return int(math.floor(leg_time_s / dt + 1e-6))


def jittered_starts(env, route: LoopRoute, keys):
    """(R, 3) start poses: the route's start moved by up to JITTER_XY / JITTER_YAW, one per key.

    JITTER_CANDIDATES candidates at once, the first with footprint clearance >= start_clearance
    (bounded, jittable, as envs.sampling does); the exact start if none is clear."""
    env = env.unwrapped
    start = jnp.asarray(route.start, jnp.float32)
    scale = jnp.asarray([JITTER_XY, JITTER_XY, JITTER_YAW], jnp.float32)

    def one(key):
        poses = start + scale * jax.random.uniform(key, (JITTER_CANDIDATES, 3), minval=-1.0, maxval=1.0)
        ok = env.clearance(poses) >= env.config.start_clearance
        return jnp.where(ok.any(), poses[jnp.argmax(ok)], start)

    return jax.vmap(one)(keys)


# ---------------------------------------------------------------------------------- policies
class StatefulPolicy(NamedTuple):
    """A loop policy that carries state of its own from step to step (a pytree)."""
    init: object        # init(batched State) -> carry
    act: object         # act(batched State, carry) -> ((R, 2) actions, carry)


def planner_policy(planner, seed: int = 0) -> StatefulPolicy:
    """The classical baseline (envs/planner.py DWAPlanner) as a loop policy: it carries the
    planner state; at each new leg its progress watch (patience) starts again, its scan memory
    is kept (the marks are in the odometry frame). Laser noise from fold_in(seed, step, rep)."""
    base = jax.random.PRNGKey(seed)

    def init(state):
        return {"planner": jax.vmap(planner.init)(state), "leg": state.info["leg"],
                "t": jnp.int32(0)}

    def act(state, carry):
        p = carry["planner"]
        fresh = state.info["leg"] != carry["leg"]
        p = p._replace(best_dist=jnp.where(fresh, jnp.float32(1e6), p.best_dist),
                       stall=jnp.where(fresh, 0, p.stall))
        step_key = jax.random.fold_in(base, carry["t"])
        keys = jax.vmap(lambda i: jax.random.fold_in(step_key, i))(jnp.arange(fresh.shape[0]))
        actions, p = jax.vmap(planner.action)(state, p, keys)
        return actions, {"planner": p, "leg": state.info["leg"], "t": carry["t"] + 1}

    return StatefulPolicy(init, act)


def obs_policy(fn):
    """A loop policy from a batched observation policy `fn(obs) -> actions` (what learners see)."""
    return lambda state: fn(state.obs)


def expert_policy(expert, route: LoopRoute):
    """The privileged expert as a loop policy: one cost-to-go field per goal, computed here once
    (not per step), and the field of each repetition's current leg."""
    goals = jnp.asarray(route.goals, jnp.float32)
    fields = jax.jit(jax.vmap(expert.field))(goals)
    last = goals.shape[0] - 1

    def policy(state):
        field = fields[jnp.minimum(state.info["leg"], last)]
        return jax.vmap(expert.action)(field, state.info["pose"], state.info["goal_xy"],
                                       state.info.get("peds"))

    return policy


# ---------------------------------------------------------------------------------- the loop
def run_loop(env, policy, route: LoopRoute, keys, leg_time_s: float = 60.0,
             goal_radius: float | None = None, put_back: LegPaths | None = None) -> dict:
    """One loop repetition per key ((R, 2) keys: jittered start and render noise), all at once.

    jit/vmap-able (call it inside jax.jit). One `lax.scan` over legs x leg_time_s / dt steps:
    every leg ends in time, so no repetition can run out. Returns per-step (T, R) records
    'pose' (after the step and any put-back), 'driven' (where the step itself took the robot),
    'leg' (the leg the step belonged to), 'active' (the step belonged to the loop), 'reached',
    'timeout', 'collision' (bool), plus 'start_pose' (R, 3) and 'goals' (legs, 2)."""
    split = jax.vmap(jax.random.split)(keys)
    return loop_from(env, policy, route, jittered_starts(env, route, split[:, 0]), split[:, 1],
                     leg_time_s, goal_radius, put_back)


def loop_from(env, policy, route: LoopRoute, starts, keys, leg_time_s: float = 60.0,
              goal_radius: float | None = None, put_back: LegPaths | None = None) -> dict:
    """`run_loop` from given (R, 3) start poses; `keys` (R, 2) drive only the render noise.
    The route is Python data, so it is checked (`check_route`) even under jit."""
    env = env.unwrapped
    route = LoopRoute(*route)
    check_route(env, route)
    goals = jnp.asarray(route.goals, jnp.float32)
    legs = goals.shape[0]
    leg_steps = leg_step_count(leg_time_s, env.dt)
    radius = env.config.goal_radius if goal_radius is None else goal_radius
    check(isinstance(radius, (int, float)) and math.isfinite(radius) and radius > 0,
          f"goal_radius must be a positive number of metres, got {radius!r}")
    state = jax.vmap(lambda k, p: env.reset_to(k, p, goals[0]))(keys, starts)
    state = state.replace(info={**state.info, "leg": jnp.zeros(starts.shape[0], jnp.int32)})
    step = jax.vmap(functools.partial(_loop_step, env, goals, leg_steps, radius, put_back))
    if not isinstance(policy, StatefulPolicy):
        policy = StatefulPolicy(lambda _: (), lambda s, c, fn=policy: (fn(s), c))

    def live(carry):
        state, clock, memory = carry
        action, memory = policy.act(state, memory)
        state, clock, record = step(state, clock, action)
        return (state, clock, memory), record

    def idle(carry):
        # every repetition is done: skip the policy, physics and rendering of the remaining steps
        state = carry[0]
        pose, leg = state.info["pose"], state.info["leg"]
        off = jnp.zeros_like(leg, bool)
        return carry, {"pose": pose, "driven": pose, "leg": leg, "active": off, "reached": off,
                       "timeout": off, "collision": off}

    def body(carry, _):
        return jax.lax.cond(jnp.any(carry[0].info["leg"] < legs), live, idle, carry)

    clock = jnp.zeros(starts.shape[0], jnp.int32)
    _, records = jax.lax.scan(body, (state, clock, policy.init(state)), None,
                              length=legs * leg_steps)
    return {**records, "start_pose": starts, "goals": goals}


def _loop_step(env, goals, leg_steps, radius, paths, state, clock, action):
    """One env step of one repetition with the loop's rules (module docstring) on top."""
    legs = goals.shape[0]
    leg = state.info["leg"]
    active = leg < legs
    tr = env.transition(state, action)
    collision = active & (tr.collision > 0)
    # as in NavEnv, a collision wins over reaching the goal in the same step
    reached = active & ~collision & (jnp.linalg.norm(tr.pose[:2] - state.info["goal_xy"]) <= radius)
    clock = clock + 1
    timeout = active & ~reached & (clock >= leg_steps)
    pose, carried = _human(paths, jnp.minimum(leg, legs - 1), tr.pose, collision, timeout)
    ended = reached | timeout
    next_leg = leg + ended.astype(jnp.int32)
    goal = goals[jnp.minimum(next_leg, legs - 1)]
    data = env.data_at(pose, tr.data, where=carried)
    obs = env.observe(tr.key_noise, pose, goal, data, state.obs["image"], first=carried, look=tr.dr,
                      peds=tr.peds)
    nxt = env.pack(state, tr, obs, data, pose, goal, tr.steps, jnp.linalg.norm(goal - pose[:2]), tr.omega)
    nxt = nxt.replace(info={**nxt.info, "leg": next_leg})
    # a finished repetition keeps its last state, so nothing after its loop is ever counted
    nxt = jax.tree_util.tree_map(lambda n, s: jnp.where(active, n, s), nxt, state)
    record = {"pose": nxt.info["pose"], "driven": jnp.where(active, tr.pose, state.info["pose"]),
              "leg": leg, "active": active, "reached": reached, "timeout": timeout,
              "collision": collision}
    return nxt, jnp.where(ended, 0, clock), record


def _human(paths, leg, driven, collision, timeout):
    """(pose, carried): where the human puts the robot after this step, and whether they did."""
    if paths is None:
        return driven, jnp.bool_(False)
    pose = jnp.where(timeout, paths.arrival[leg],
                     jnp.where(collision, nearest_path_pose(paths, leg, driven[:2]), driven))
    return pose, collision | timeout


def nearest_path_pose(paths: LegPaths, leg, xy):
    """The pose of leg `leg`'s expert path nearest to xy; of equally near ones the latest."""
    d = jnp.linalg.norm(paths.poses[leg, :, :2] - xy, axis=-1)
    d = jnp.where(paths.valid[leg], d, jnp.inf)
    index = jnp.arange(d.shape[0])
    return paths.poses[leg, jnp.argmax(jnp.where(d <= jnp.min(d) + _TIE_M, index, -1))]


# ---------------------------------------------------------------------------------- expert paths
def expert_paths(env, route: LoopRoute, expert=None, keys=None, leg_time_s: float = 60.0,
                 goal_radius: float | None = None, jit_options: dict | None = None) -> LegPaths:
    """The expert's loop from the route's exact start without put-backs, cut into legs.

    Also drives it from one jittered start per key ((R, 2) `keys`, optional), all at once.
    Host-side (it checks the result): GTRLError unless the expert reaches every goal in time
    without a collision from every start, since its path must be a safe place to put a robot
    back on and the route must be drivable from wherever a repetition starts."""
    env = env.unwrapped
    route = LoopRoute(*route)
    policy = expert_policy(expert or Expert(env), route)
    starts = jnp.asarray(route.start, jnp.float32)[None]
    if keys is not None:
        starts = jnp.concatenate([starts, jittered_starts(env, route, keys)])
    noise = jax.random.split(jax.random.PRNGKey(0), starts.shape[0])
    run = jax.jit(lambda s, k: loop_from(env, policy, route, s, k, leg_time_s, goal_radius),
                  **(jit_options or {}))
    records = jax.tree_util.tree_map(np.asarray, run(starts, noise))
    for row in summarise_legs(records, env.dt)["legs"]:
        if row["reached"] < row["repetitions"] or row["collisions"]:
            raise GTRLError(f"the expert does not drive loop route {route} in world "
                            f"{env.world.name!r}: leg {row['goal']} was reached from "
                            f"{row['reached']} of {row['repetitions']} starts within {leg_time_s} s, "
                            f"with {row['collisions']} collision(s); pick other goals")
    return _cut_legs(records, len(route.goals))


def _cut_legs(records, legs: int) -> LegPaths:
    """LegPaths from the numpy records of one repetition (index 0) that reached every goal."""
    active = records["active"][:, 0]
    leg = records["leg"][:, 0][active]
    # seq[i] is the pose before step i; leg k's steps a..b drove seq[a] .. seq[b + 1]
    seq = np.concatenate([records["start_pose"][:1], records["pose"][:, 0][active]])
    pieces = []
    for k in range(legs):
        steps = np.flatnonzero(leg == k)
        pieces.append(seq[steps[0]:steps[-1] + 2])
    width = max(len(p) for p in pieces)
    poses = np.stack([np.concatenate([p, np.repeat(p[-1:], width - len(p), 0)]) for p in pieces])
    valid = np.arange(width)[None] < np.array([len(p) for p in pieces])[:, None]
    return LegPaths(poses=jnp.asarray(poses, jnp.float32), valid=jnp.asarray(valid),
                    arrival=jnp.asarray(np.stack([p[-1] for p in pieces]), jnp.float32))


# ---------------------------------------------------------------------------------- bookkeeping
def _stats(values) -> dict:
    """Mean and (population) std of a 1-D array; NaN for an empty one."""
    values = np.asarray(values, np.float64)
    if values.size == 0:
        return {"mean": math.nan, "std": math.nan}
    return {"mean": float(values.mean()), "std": float(values.std())}


def summarise_legs(records: dict, dt: float) -> dict:
    """Per goal and whole-loop statistics from `run_loop`'s records (numpy, no jax).

    Per leg (goal 1..n): success = the fraction of repetitions that reached the goal in time;
    distance driven (m, put-backs not counted) and time (s = steps x dt) mean and std over the
    repetitions that reached it; collisions and timeouts (totals); engagements (= both) mean
    per repetition and total; clean = reached without an engagement in that leg. Loop: success
    = every goal reached, clean = that with no engagement at all, distance and time over the
    repetitions that reached every goal, engagements per repetition."""
    r = {k: np.asarray(v) for k, v in records.items()}
    active = r["active"].astype(bool)
    prev = np.concatenate([r["start_pose"][None], r["pose"][:-1]], axis=0)
    moved = np.linalg.norm(r["driven"][..., :2] - prev[..., :2], axis=-1) * active
    reps = active.shape[1]
    legs, totals = [], {"reached": [], "distance": [], "steps": [], "engagements": []}
    for k in range(len(r["goals"])):
        mine = active & (r["leg"] == k)
        reached = (r["reached"] & mine).any(axis=0)
        distance, steps = (moved * mine).sum(axis=0), mine.sum(axis=0)
        collisions, timeouts = (r["collision"] & mine).sum(axis=0), (r["timeout"] & mine).sum(axis=0)
        engagements = collisions + timeouts
        legs.append({"goal": k + 1, "goal_xy": [float(v) for v in r["goals"][k]],
                     "repetitions": reps, "reached": int(reached.sum()),
                     "success": float(reached.mean()),
                     "clean": float((reached & (engagements == 0)).mean()),
                     "distance_m": _stats(distance[reached]),
                     "time_s": _stats(steps[reached] * dt),
                     "collisions": int(collisions.sum()), "timeouts": int(timeouts.sum()),
                     "engagements": {"mean": float(engagements.mean()), "total": int(engagements.sum())}})
        for name, v in zip(totals, (reached, distance, steps, engagements)):
            totals[name].append(v)
    every = np.all(totals["reached"], axis=0)
    engagements = np.sum(totals["engagements"], axis=0)
    loop = {"repetitions": reps, "reached": int(every.sum()), "success": float(every.mean()),
            "clean": float((every & (engagements == 0)).mean()),
            "distance_m": _stats(np.sum(totals["distance"], axis=0)[every]),
            "time_s": _stats(np.sum(totals["steps"], axis=0)[every] * dt),
            "engagements": {"mean": float(engagements.mean()), "total": int(engagements.sum())}}
    return {"legs": legs, "loop": loop}


# ---------------------------------------------------------------------------------- reporting
def _mean_std(s: dict, digits: int) -> str:
    """'mean ± std' of a statistics dict, 'n/a' where nothing was reached."""
    if not math.isfinite(s["mean"]):
        return "n/a"
    return f"{s['mean']:.{digits}f} ± {s['std']:.{digits}f}"


def loop_table(summaries_by_method: dict) -> str:
    """Markdown table, rows grouped by goal (1..n, then the whole loop): method, success,
    distance and time (mean ± std over reached goals), engagements (per repetition, total)."""
    lines = ["| Goal | Method | Success | Distance (m) | Time (s) | Engagements / rep (total) |",
             "|---|---|---|---|---|---|"]
    first = next(iter(summaries_by_method.values()), None)
    check(first is not None, "loop_table needs at least one method")
    rows = [(str(leg["goal"]), lambda s, i=i: s["legs"][i]) for i, leg in enumerate(first["legs"])]
    for goal, pick in rows + [("loop", lambda s: s["loop"])]:
        for method, summary in summaries_by_method.items():
            row = pick(summary)
            e = row["engagements"]
            lines.append(f"| {goal} | {method} | {row['success']:.2f} ({row['reached']}/"
                         f"{row['repetitions']}) | {_mean_std(row['distance_m'], 2)} | "
                         f"{_mean_std(row['time_s'], 1)} | {e['mean']:.2f} ({e['total']}) |")
    return "\n".join(lines) + "\n"


def _polylines(records, rep: int):
    """(driven polylines, pick-up points) of one repetition: a line breaks where a human
    carried the robot; pick-up points are where collisions and failed legs happened."""
    active = records["active"][:, rep].astype(bool)
    pose, driven = records["pose"][active, rep, :2], records["driven"][active, rep, :2]
    carried = (records["collision"][active, rep] | records["timeout"][active, rep]).astype(bool)
    lines, line = [], [records["start_pose"][rep, :2]]
    for t in range(len(pose)):
        line.append(driven[t])
        if carried[t]:
            lines.append(line)
            line = [pose[t]]
    lines.append(line)
    return lines, driven[carried]


def loop_figure(world, records_by_method: dict, path, height_px: int = 600) -> None:
    """Top-down PNG at `path`: the world (envs.views.top_down_map) with the first method's mean
    start (arrow) and goals (numbered); every repetition of every method as a thin line in the
    method's colour, its engagements as x (where a collision or a failed leg made a human carry
    the robot); a legend below. Written atomically (temp file + rename, the umask's mode)."""
    check(len(records_by_method) >= 1, "loop_figure needs at least one method")
    folder = os.path.dirname(os.path.abspath(os.fspath(path)))
    check(os.path.isdir(folder), f"output folder {folder!r} does not exist; create it first")
    world = load_world(world)
    runs = {m: {k: np.asarray(v) for k, v in rec.items()} for m, rec in records_by_method.items()}
    first = next(iter(runs.values()))
    starts = first["start_pose"]
    # the mean start, its yaw averaged on the circle (a plain mean fails across +-pi)
    start = (*starts[:, :2].mean(axis=0),
             math.atan2(np.sin(starts[:, 2]).mean(), np.cos(starts[:, 2]).mean()))
    img = top_down_map(world, [start], height_px, numbers=False)
    xmin, ymin, _, ymax = world.bounds
    scale = height_px / (ymax - ymin)
    _draw_runs(img, runs, lambda xy: ((float(xy[0]) - xmin) * scale, (ymax - float(xy[1])) * scale),
               first["goals"])
    out = _with_legend(img, list(runs))
    write_atomic(path, lambda f: out.save(f, format="PNG"), suffix=".png")


def _draw_runs(img, runs: dict, px, goals) -> None:
    """Trajectories and engagements of every method (in its colour), then the numbered goals."""
    draw = ImageDraw.Draw(img)
    for colour, rec in zip(itertools.cycle(_COLOURS), runs.values()):
        for rep in range(rec["start_pose"].shape[0]):
            lines, pickups = _polylines(rec, rep)
            for line in lines:
                if len(line) > 1:
                    draw.line([px(p) for p in line], fill=colour, width=1)
            for p in pickups:
                x, y = px(p)
                draw.line([(x - 4, y - 4), (x + 4, y + 4)], fill=colour, width=2)
                draw.line([(x - 4, y + 4), (x + 4, y - 4)], fill=colour, width=2)
    for i, goal in enumerate(goals):
        x, y = px(goal)
        draw.ellipse([x - 8, y - 8, x + 8, y + 8], fill=(255, 255, 255), outline=(0, 0, 0), width=2)
        draw.text((x - 3, y - 6), str(i + 1), fill=(0, 0, 0))


def _with_legend(img, methods: list):
    """The image with a legend strip below: one colour line per method, and what x means."""
    legend = Image.new("RGB", (img.width, 14 * len(methods) + 6), (255, 255, 255))
    draw = ImageDraw.Draw(legend)
    for i, (colour, method) in enumerate(zip(itertools.cycle(_COLOURS), methods)):
        draw.line([(6, 10 + 14 * i), (30, 10 + 14 * i)], fill=colour, width=3)
        draw.text((36, 4 + 14 * i), str(method), fill=(0, 0, 0))
    draw.text((max(img.width - 220, 120), 4), "x: engagement (collision / failed leg)", fill=(0, 0, 0))
    out = Image.new("RGB", (img.width, img.height + legend.height), (255, 255, 255))
    out.paste(img, (0, 0))
    out.paste(legend, (0, img.height))
    return out


__all__ = ["JITTER_CANDIDATES", "JITTER_XY", "JITTER_YAW", "LOOP_ROUTES", "LegPaths", "LoopRoute",
           "check_route", "expert_paths", "expert_policy", "jittered_starts", "leg_step_count",
           "loop_figure", "loop_from", "loop_table", "nearest_path_pose", "obs_policy",
           "planner_policy", "run_loop", "StatefulPolicy", "summarise_legs"]
