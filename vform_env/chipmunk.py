"""pymunk's cffi layer as :class:`vform_env.world.World` drives it.

The World steps its space straight through pymunk's cffi library: one call writes every
body's velocity for a substep (pymunk.batch's iterator, with its record built once), one
calls ``cpSpaceStep``, without the per-call set-up of ``pymunk.batch.set_space_bodies`` and
``Space.step``. That path reads pymunk's private state (tested with pymunk 7.4); where a
release lacks any of it, :data:`DIRECT` is false and the World steps through the public API
instead (the same physics, slower). Here too: what keeps a World's space from being freed
after cffi's callbacks are gone at exit (:func:`track`).

With :mod:`vform_env.world` and :mod:`vform_env.obstacle_shapes`, the only modules that
touch pymunk.
"""

from __future__ import annotations

import atexit
import contextlib
import weakref

import numba
import numpy as np
import pymunk
import pymunk.batch
from pymunk._chipmunk import ffi, lib

__all__ = [
    "DIRECT",
    "GET_BODIES",
    "POSE_FIELDS",
    "QUEUES",
    "SET_BODIES",
    "VELOCITY_FIELDS",
    "batch_data",
    "ffi",
    "lib",
    "track",
    "velocity_plan",
]

VELOCITY_FIELDS = pymunk.batch.BodyFields.VELOCITY | pymunk.batch.BodyFields.ANGULAR_VELOCITY
POSE_FIELDS = pymunk.batch.BodyFields.POSITION | pymunk.batch.BodyFields.ANGLE
# pymunk's batch iterators, called straight through its cffi library (what
# pymunk.batch.get_space_bodies / set_space_bodies call, without their per-call set-up).
GET_BODIES = ffi.addressof(lib, "pmSpaceBodyGetIteratorFuncBatched")
SET_BODIES = ffi.addressof(lib, "pmSpaceBodySetIteratorFuncBatched")
# What Space.step handles around cpSpaceStep (bodies to check, shapes removed since the last
# step, deferred additions / removals, post-step callbacks): pymunk empties them in place and
# never replaces them, so a World reads them once and checks them before each substep.
QUEUES = (
    "_bodies_to_check",
    "_removed_shapes",
    "_add_later",
    "_remove_later",
    "_post_step_callbacks",
)
DIRECT = all(hasattr(pymunk.Space(), a) for a in ("_space", *QUEUES)) and all(
    hasattr(pymunk.batch.Buffer(), a) for a in ("_float_arr", "_int_arr")
)
"""Whether this pymunk has the private state the direct path reads."""

# Every World alive, emptied when the interpreter exits (before it tears modules down). A World
# collected after that (one reachable from a module's globals through a cycle, as when a
# function of ``__main__`` is patched into its class) is freed by pymunk after cffi's
# callbacks are gone: pymunk then cannot list what is left in the space it frees ("...
# IteratorFunc() called, but @ffi.def_extern() was not called") and the process crashes on
# exit. An empty space needs no listing.
_LIVE: weakref.WeakSet = weakref.WeakSet()


def track(world) -> None:
    """Empties ``world``'s space at exit if it is still alive then (its ``_empty()``)."""
    _LIVE.add(world)


@atexit.register
def _empty_live_worlds() -> None:
    # Best effort, World by World: one that cannot be emptied must not leave the others
    # full (each would crash the exit). A handler registered before this module was imported
    # runs after this one and finds the spaces empty.
    for world in list(_LIVE):
        with contextlib.suppress(Exception):
            world._empty()


def batch_data(fields: pymunk.batch.BodyFields, buffer: pymunk.batch.Buffer):
    """The ``pmBatchedData`` record pymunk.batch builds on every call, built once."""
    data = ffi.new("pmBatchedData *")
    data.fields = fields.value
    data.floatArray = buffer._float_arr
    data.intArray = buffer._int_arr
    return data


@numba.njit(cache=True)
def velocity_plan(
    headings: np.ndarray, commands: np.ndarray, h: float, rows: np.ndarray, plan: np.ndarray
) -> None:
    """World velocities of every robot at every substep, written into ``plan``.

    Bodies spin at exactly the commanded rate (infinite inertia, no friction), so the
    heading at substep ``k`` is ``theta + k h w`` in closed form.
    """
    for k in range(plan.shape[0]):
        for i in range(commands.shape[0]):
            theta = headings[i] + k * h * commands[i, 2]
            c, s = np.cos(theta), np.sin(theta)
            r = rows[i]
            plan[k, r, 0] = c * commands[i, 0] - s * commands[i, 1]
            plan[k, r, 1] = s * commands[i, 0] + c * commands[i, 1]
            plan[k, r, 2] = commands[i, 2]
