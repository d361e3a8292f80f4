"""The whole DMPC team step in one compiled call: every robot's problem, solve and message.

:meth:`controllers.dmpc.DMPCTeam.step` with the default solver (:func:`solve_local`,
``solver="sqp"``) runs here instead of its per-robot Python loop: the same reads of the
message bus, anchors, silence hold, neighbours, nearby robots, moving obstacles, failed
robots' fixed poses, obstacle selection, solve, fallbacks ("solved", "shifted",
"stopped"), rollout and publication, robot by robot in the same order, on packed arrays
(:mod:`controllers.packing`: ragged per-robot lists as flat arrays with offsets) and the
team's array state (:class:`controllers.packing.TeamState`, the bus's rings).
The arithmetic is the per-robot path's, operation for operation, so both give the same
commands to the last bit.

Why one call: at 201 robots the per-robot loop spent several times the solves' time in
Python glue. Why it may run in parallel: a robot reads only its parent's message (published
earlier in the step) and its children's (from the previous step), so the subtrees under the
leader (the V's two branches) never read each other; they run on separate threads once the
leader is done (``DMPCTeam.parallel``), each in layer order.

Per-robot solve times are read from the CPU's cycle counter around each solve (x86-64; on
other machines the kernel's wall time is shared equally), converted at a rate measured once
per process (:func:`cycle_rate`).
"""

from __future__ import annotations

import math
import platform
import time

import numpy as np
from llvmlite import ir
from numba import njit, prange, types
from numba.core import cgutils
from numba.extending import intrinsic

from controllers.bus import NO_STEP
from controllers.cost import _rollout_kernel
from controllers.local import _solve_sqp
from controllers.packing import settings
from controllers.problem import _slot_targets
from controllers.sqp import STATUS_NAMES

__all__ = ["OUTCOMES", "PARALLEL", "cycle_rate", "run_step"]

# Whether a team runs its branches on separate threads by default (DMPCTeam.parallel). Off:
# on the 2-core machine shared with other jobs, waking the second thread every step cost
# more than it saved (benchmarks/solver.py measures both).
PARALLEL = False
OUTCOMES = ("solved", "shifted", "stopped")
_ERROR = STATUS_NAMES.index("error")
_HAS_COUNTER = platform.machine().lower() in ("x86_64", "amd64")


@intrinsic
def _cycles(typingctx):
    """The CPU's time-stamp counter (x86-64), 0 elsewhere: ~10 ns, callable in kernels."""

    def codegen(context, builder, signature, args):
        if not _HAS_COUNTER:
            return ir.Constant(ir.IntType(64), 0)
        fnty = ir.FunctionType(ir.IntType(64), [])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.readcyclecounter")
        return builder.call(fn, [])

    return types.int64(), codegen


@njit(cache=True)
def _now():
    return _cycles()


_RATE: list[float] = []


def cycle_rate() -> float:
    """Counter ticks per second, measured once per process over ~2 ms (0: no counter)."""
    if not _RATE:
        _now()
        rate = 0.0
        if _HAS_COUNTER:
            t0, c0 = time.perf_counter(), _now()
            while time.perf_counter() - t0 < 2e-3:
                pass
            c1, t1 = _now(), time.perf_counter()
            rate = (c1 - c0) / (t1 - t0) if c1 > c0 else 0.0
        _RATE.append(rate)
    return _RATE[0]


# --------------------------------------------------------------------------- the kernel


@njit(cache=True, error_model="numpy")
def _read(bus, link, sender, step, use_age, age, out):
    """:meth:`MessageBus.receive` in place: the message ``link`` delivers, aligned to
    ``step`` into ``out``. Returns ``(found, published step)``; updates the held copy."""
    sent_step, sent_states, sent_count, sent_head, held_step, held_states = bus
    slots = sent_step.shape[1]
    if not use_age:
        if sent_count[sender] == 0:
            return False, 0
        chosen = sent_head[sender]
        published = sent_step[sender, chosen]
        src = sent_states[sender, chosen]
    else:
        if age < 0:
            return False, 0
        newest = step - age
        held = held_step[link]
        from_held = held != NO_STEP and held <= newest
        chosen = -1
        for k in range(sent_count[sender]):
            slot = (sent_head[sender] - k) % slots
            if sent_step[sender, slot] <= newest:
                if not from_held or sent_step[sender, slot] > held:
                    chosen = slot
                break
        if chosen >= 0:
            held_step[link] = sent_step[sender, chosen]
            held_states[link, :, :] = sent_states[sender, chosen]
        elif not from_held:
            return False, 0
        published = held_step[link]
        src = held_states[link]
    rows = src.shape[0]
    shifts = min(step - published, rows - 1)
    shifts = max(shifts, 0)
    for h in range(rows):
        r = min(h + shifts, rows - 1)
        for c in range(src.shape[1]):
            out[h, c] = src[r, c]
    return True, published


@njit(cache=True, error_model="numpy", inline="never")
def _tile(pose, out):
    for h in range(out.shape[0]):
        out[h, 0], out[h, 1], out[h, 2] = pose[0], pose[1], pose[2]


@njit(cache=True, error_model="numpy")
def _select_obstacles(cells, pose, filter_r2, max_obstacles):
    """:func:`controllers.problem.select_obstacles`: the nearest cells within ``r_filter``,
    by distance (stable), at most ``max_obstacles``."""
    m = cells.shape[0]
    keep = np.empty(m, dtype=np.int64)
    dist2 = np.empty(m)
    count = 0
    for k in range(m):
        dx, dy = cells[k, 0] - pose[0], cells[k, 1] - pose[1]
        d2 = dx * dx + dy * dy
        if d2 <= filter_r2:
            keep[count] = k
            dist2[count] = d2
            count += 1
    order = np.argsort(dist2[:count], kind="mergesort")
    size = min(count, max_obstacles)
    out = np.empty((size, 2))
    for q in range(size):
        out[q, 0], out[q, 1] = cells[keep[order[q]], 0], cells[keep[order[q]], 1]
    return out


@njit(cache=True, error_model="numpy")
def _robot(i, topo, inputs, bus, state, cfg, step, out):
    """One robot's cycle, exactly as :meth:`DMPCTeam.step`'s loop body does it."""
    parent, parent_link, track, offsets, link_ptr, link_sender, link_distance = topo
    (
        poses,
        reference,
        obs_ptr,
        obs_cells,
        near_ptr,
        near_idx,
        fixed_ptr,
        fixed_poses,
        mov_ptr,
        mov_pos,
        mov_vel,
        mov_rad,
        use_age,
        link_age,
    ) = inputs
    plan, has_plan, plan_age, hold_point, holding = state
    lower, upper, max_it, opt_tol, step_tol, hess_mode, params, filter_r2 = cfg[:8]
    max_obstacles, robot_radius, moving_margin, dt, silence_timeout = cfg[8:]
    commands, predictions, cycles, iterations, status, outcome, cost = out
    H = plan.shape[1]
    pose = poses[i]
    anchor = np.empty((H + 1, 3))
    have_anchor, hold = True, False
    p = parent[i]
    if p < 0:
        anchor[:, :] = reference
    else:
        pl = parent_link[i]
        have_anchor, published = _read(
            bus, pl, p, step, use_age, link_age[pl] if use_age else 0, anchor
        )
        silent = step - published if have_anchor else step
        hold = use_age and silent > silence_timeout
    first, last = link_ptr[i], link_ptr[i + 1]
    neighbours = np.empty((last - first, H + 1, 3))
    for e in range(first, last):
        j = link_sender[e]
        if j == p:
            if have_anchor:
                neighbours[e - first, :, :] = anchor
            else:
                _tile(poses[j], neighbours[e - first])
        else:
            found, _ = _read(
                bus, e, j, step, use_age, link_age[e] if use_age else 0, neighbours[e - first]
            )
            if not found:  # before a neighbour's first message, assume it stands still
                _tile(poses[j], neighbours[e - first])
    if not have_anchor:  # nothing from the parent yet: hold
        _tile(pose, anchor)
        hold = True
    seen = near_ptr[i + 1] - near_ptr[i]
    held = fixed_ptr[i + 1] - fixed_ptr[i]
    sensed = mov_ptr[i + 1] - mov_ptr[i]
    others = np.empty((seen + held + sensed, H + 1, 3))
    others_radius = np.zeros(seen + held + sensed)
    for r in range(seen):
        j = near_idx[near_ptr[i] + r]
        found = False
        for e in range(first, last):
            if link_sender[e] == j:
                found, _ = _read(bus, e, j, step, use_age, link_age[e] if use_age else 0, others[r])
                break
        if not found:
            _tile(poses[j], others[r])
    for r in range(held):
        _tile(fixed_poses[fixed_ptr[i] + r], others[seen + r])
    for r in range(sensed):
        q, row = mov_ptr[i] + r, seen + held + r
        for h in range(H + 1):
            t = h * dt  # constant velocity over the horizon; the heading column is unused
            others[row, h, 0] = mov_pos[q, 0] + t * mov_vel[q, 0]
            others[row, h, 1] = mov_pos[q, 1] + t * mov_vel[q, 1]
            others[row, h, 2] = 0.0
        others_radius[row] = mov_rad[q] - robot_radius + moving_margin
    offset = offsets[i]
    if not hold:
        holding[i] = False
    else:
        if not holding[i]:
            hold_point[i, :] = pose
            holding[i] = True
        _tile(hold_point[i], anchor)
        offset = np.zeros(2)
    target = np.empty((H + 1, 3))
    _slot_targets(anchor, offset, target)
    obstacles = _select_obstacles(
        obs_cells[obs_ptr[i] : obs_ptr[i + 1]], pose, filter_r2, max_obstacles
    )
    x0 = np.zeros(3 * H)
    if has_plan[i]:
        for h in range(H):
            src = min(h + 1, H - 1)
            x0[3 * h], x0[3 * h + 1], x0[3 * h + 2] = (
                plan[i, src, 0],
                plan[i, src, 1],
                plan[i, src, 2],
            )
    x = np.empty(3 * H)
    start = _cycles()
    cost[i], iterations[i], status[i] = _solve_sqp(
        x0,
        lower,
        upper,
        max_it,
        opt_tol,
        step_tol,
        hess_mode,
        pose,
        target,
        track[i] or hold,
        neighbours,
        link_distance[first:last],
        obstacles,
        others,
        others_radius,
        params,
        x,
    )
    cycles[i] = _cycles() - start
    finite = True
    for k in range(3 * H):
        finite = finite and math.isfinite(x[k])
    if status[i] != _ERROR and finite:
        plan[i, :, :] = x.reshape((H, 3))
        has_plan[i], plan_age[i], outcome[i] = True, 0, 0
        used = plan[i]
    elif has_plan[i] and plan_age[i] + 1 < H:
        for h in range(H - 1):
            plan[i, h, :] = plan[i, h + 1]
        plan_age[i] += 1
        outcome[i] = 1
        used = plan[i]
    else:  # no plan left: stand still, and keep stopping until a solve succeeds again
        has_plan[i], plan_age[i], outcome[i] = False, 0, 2
        used = np.zeros((H, 3))
    commands[i, :] = used[0]
    _rollout_kernel(pose, used, dt, predictions[i])
    # Publish: the next slot of robot i's ring.
    sent_step, sent_states, sent_count, sent_head = bus[0], bus[1], bus[2], bus[3]
    slot = (sent_head[i] + 1) % sent_step.shape[1]
    sent_step[i, slot] = step
    sent_states[i, slot, :, :] = predictions[i]
    sent_head[i] = slot
    sent_count[i] = min(sent_count[i] + 1, sent_step.shape[1])


@njit(cache=True, error_model="numpy")
def _step_serial(groups, order, topo, inputs, bus, state, cfg, step, out):
    """Every robot in turn, group by group (one thread)."""
    for q in range(order.shape[0]):
        _robot(order[q], topo, inputs, bus, state, cfg, step, out)


@njit(cache=True, error_model="numpy", parallel=True)
def _step_parallel(groups, order, topo, inputs, bus, state, cfg, step, out):
    """The leader's group first, then every subtree at once, each on a thread."""
    # One prange, run twice (phase 0: the leader's group alone), so one call site of the
    # robot kernel: LLVM inlines it, with the whole solver, at each one.
    for phase in range(2):
        lo, hi = (0, 1) if phase == 0 else (1, groups.shape[0] - 1)
        for g in prange(lo, hi):
            for q in range(groups[g], groups[g + 1]):
                _robot(order[q], topo, inputs, bus, state, cfg, step, out)


def run_step(team, packed: tuple):
    """One team cycle in the kernel. Returns ``(commands, predictions, solve_time,
    iterations, status names, outcome names)`` and the cost, and updates the team's state
    and bus."""
    layout, bus, n, H = team._layout, team.bus, team.formation.num_robots, team.config.horizon
    if bus.sent_states is None:
        bus._allocate((H + 1, 3))
    topo = (
        layout.parent,
        layout.parent_link,
        layout.track,
        layout.offset,
        bus.link_ptr,
        bus.link_sender,
        layout.neighbour_distance,
    )
    rings = (
        bus.sent_step,
        bus.sent_states,
        bus.sent_count,
        bus.sent_head,
        bus.held_step,
        bus.held_states,
    )
    commands, predictions = np.zeros((n, 3)), np.zeros((n, H + 1, 3))
    cycles, iterations = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
    status, outcome, cost = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64), np.zeros(n)
    out = (commands, predictions, cycles, iterations, status, outcome, cost)
    kernel = _step_parallel if team.parallel else _step_serial
    start = time.perf_counter()
    kernel(
        layout.groups,
        layout.order,
        topo,
        packed,
        rings,
        team.state.arrays(),
        settings(team.config),
        team.step_count,
        out,
    )
    wall = time.perf_counter() - start
    bus.latest_object.clear()  # every sender's newest message is now the kernel's copy
    bus.messages += n
    rate = cycle_rate()
    solve_time = cycles / rate if rate > 0 else np.full(n, wall / max(n, 1))
    names = tuple(STATUS_NAMES[c] for c in status.tolist())
    results = tuple(OUTCOMES[c] for c in outcome.tolist())
    return commands, predictions, solve_time, iterations, names, results, cost
