"""The 2-D physics: omni robots among grid obstacles, simulated with pymunk.

This module, :mod:`vform_env.chipmunk` (its cffi layer) and :mod:`vform_env.obstacle_shapes`
are the only ones that touch pymunk. Each episode gets a fresh :class:`World`:

* obstacles are static boxes on a static body of the World's own, built from the occupancy
  grid with runs of occupied cells merged into rectangles (:func:`merge_cells`), so a 200x200
  map becomes a few hundred shapes at most, a 1674 x 1006 warehouse scan at 0.03 m ~9,000.
  The rectangles are computed once per map (kept with the :class:`GridMap`), and so, in effect,
  are the pymunk shapes: a World that is dropped gives its shapes back to a pool kept with the
  map, and the next World on that map takes them (:mod:`vform_env.obstacle_shapes` says why:
  garbage-collector pauses). A rebuild of the space (below) and a new World both move the
  shapes into the new space in the same order, so they get the same ids as fresh shapes
  would;
* robots are dynamic discs with infinite moment of inertia (contacts never spin them), no
  friction and no bounce. Every physics substep the body-frame command is rotated by the
  body's *current* heading and written to the body's velocity, so free motion follows the
  continuous omni kinematics (eq. 3) and contacts stop the robot at the obstacle surface;
* moving obstacles (:mod:`vform_env.moving`) are kinematic discs: their centre is set to its
  path's position at the start of every control step and moves at the chord velocity to the
  next one, so it is exactly on its path at every control step; they push robots and are not
  pushed (infinite mass), and pass through walls and each other;
* a robot that *fails* (:meth:`World.fail`) either stops, becoming a kinematic body at rest
  (an obstacle the others must avoid, not pushed by them), or is removed (its disc leaves the
  space; its body stays, at rest, so the batch tables keep their rows);
* collisions are counted through collision handlers: a collision is a *new* contact (its
  ``begin`` event) between a robot and an obstacle, a moving obstacle, or another robot.

Copying
-------
``copy.deepcopy(world)`` gives an independent World that steps bit-identically to the
original. pymunk's own ``Space.copy()`` cannot do that: a body's bias velocity (the
penetration correction Chipmunk applies at the start of the next substep) is not in pymunk's
pickle state, and a fresh space visits contact pairs in another order than one whose
bounding-box tree grew with the motion, which changes the solver's rounding; a copy made
mid-contact drifts by 1e-4 map units within a step. So a World keeps a *checkpoint* (poses,
velocities, step count, failed robots) and the log of the ``(commands, headings)`` it was
stepped with since (and of the failures in between), and a copy rebuilds the space from the
checkpoint and replays the log. To bound the log (an episode
may run for ever), once it holds ``rebase_after`` steps the World rebuilds *itself* from its
current state at the next quiet moment: no robot touching anything and no contact cached by
pymunk, so no bias velocity or warm-start impulse is pending and the rebuild changes no
physics, only the order in which pymunk will visit future contact pairs (trajectories with
and without rebasing have been bit-identical in every run tried, the tests included). Memory
is then ``32 N rebase_after`` bytes and a copy replays at most ``rebase_after`` steps (about
20 us each), unless one contact lasts longer. By default ``rebase_after`` is 1024 steps, or one
step per obstacle box on maps with more boxes: moving ~3 us worth of shapes per box into the
new space then costs at most ~3 us per step, where a rebuild every 1024 steps on a 9,000-box
map cost 30 us per step; a copy, which spends ~10 us per box building its own shapes, then
replays at most about three times as long as it builds.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import pymunk
import pymunk.batch

from vform_env.chipmunk import (
    DIRECT,
    GET_BODIES,
    POSE_FIELDS,
    QUEUES,
    SET_BODIES,
    VELOCITY_FIELDS,
    batch_data,
    lib,
    track,
    velocity_plan,
)
from vform_env.config import FAILURE_MODES
from vform_env.gridmap import GridMap
from vform_env.moving import MovingSet
from vform_env.obstacle_shapes import merge_cells, obstacle_boxes, take

__all__ = ["FAILURE_MODES", "StepContacts", "World", "merge_cells"]

_ROBOT_COLLISION_TYPE = 1
_OBSTACLE_COLLISION_TYPE = 2
_MOVING_COLLISION_TYPE = 3
# A robot's state in the world: 0 alive, then the failure modes by code (1 stop, 2 remove).
_ALIVE, _STOPPED, _REMOVED = 0, 1, 2


def _weak_callback(world: World, method):
    """A collision callback that calls ``method(world, ...)`` through a weak reference.

    The space then holds no reference to its World, so nothing makes a World part of a
    reference cycle and it is freed, and gives its shapes back, as soon as it is dropped.
    """
    ref = weakref.ref(world)

    def callback(arbiter: pymunk.Arbiter, space: pymunk.Space, data) -> None:
        owner = ref()
        if owner is not None:
            method(owner, arbiter, space, data)

    return callback


@dataclass(frozen=True)
class StepContacts:
    """Contacts that began during one control step.

    Attributes:
        obstacle: ``(N,)`` new robot-obstacle contacts per robot.
        robot: ``(N,)`` new robot-robot contacts per robot (each pair counts for both).
        touching: ``(N,)`` whether the robot touches anything at the end of the step.
        moving: ``(N,)`` new robot-moving-obstacle contacts per robot.
    """

    obstacle: np.ndarray
    robot: np.ndarray
    touching: np.ndarray
    moving: np.ndarray


class World:
    """A pymunk space holding the robots and the map's obstacles.

    Args:
        grid: The occupancy map; every occupied cell is a solid box.
        poses: ``(N, 3)`` initial robot poses.
        robot_radius: Disc radius [map units].
        dt: Control period [s].
        substeps: Physics substeps per control period.
        rebase_after: Logged steps after which the World restarts its replay log at the next
            quiet moment (see the module docstring): bounds memory and the cost of a copy.
            ``None``: 1024, or the number of obstacle boxes where that is larger.
        moving: The moving obstacles (``None``: none); step ``k`` of the World puts them
            where their paths are at time ``k dt``.
        start_step: The World's first step ``k`` (an episode that starts part-way along its
            reference starts its moving obstacles there too).
    """

    def __init__(
        self,
        grid: GridMap,
        poses: np.ndarray,
        robot_radius: float,
        dt: float,
        substeps: int,
        rebase_after: int | None = None,
        moving: MovingSet | None = None,
        start_step: int = 0,
    ) -> None:
        self.dt = float(dt)
        self.substeps = int(substeps)
        self.robot_radius = float(robot_radius)
        if rebase_after is not None and int(rebase_after) < 1:
            raise ValueError(f"rebase_after must be at least 1, got {rebase_after!r}")
        self.grid = grid
        poses = np.array(poses, dtype=float)
        if poses.ndim != 2 or poses.shape[1] != 3:
            raise ValueError(f"poses must have shape (N, 3), got {poses.shape}")
        self.num_robots = len(poses)
        self.moving = MovingSet(()) if moving is None else moving
        self._boxes = grid.derived("world.obstacle_boxes", lambda: obstacle_boxes(grid))
        self.num_obstacle_shapes = len(self._boxes)
        self.rebase_after = (
            max(1024, self.num_obstacle_shapes) if rebase_after is None else int(rebase_after)
        )
        self._take_obstacles()
        self.space: pymunk.Space | None = None
        capacity = min(64, self.rebase_after)
        self._log_commands = np.zeros((capacity, self.num_robots, 3))
        self._log_headings = np.zeros((capacity, self.num_robots))
        self._log_failures: list[tuple[int, int, int]] = []  # (logged step, robot, state)
        # The control step the world starts at: where the moving obstacles are on their
        # paths (an episode may start part-way along its reference).
        self.steps = int(start_step)
        self._state = np.zeros(self.num_robots, dtype=np.int64)
        self._build(poses, np.zeros_like(poses))

    def _build(self, poses: np.ndarray, velocities: np.ndarray) -> None:
        """(Re)creates the space with the robots at ``poses`` moving at ``velocities``, the
        failed ones as :meth:`fail` left them and the moving obstacles at step ``steps``.

        Also the checkpoint a copy starts from: the log of steps since is emptied.
        """
        self.space = pymunk.Space()
        track(self)
        # Push-out speed: most of a penetration is removed within one substep, so a robot
        # pressing on a wall at full speed sinks in by only a few percent of its radius.
        self.space.collision_bias = 0.2 ** (1.0 / (self.dt / self.substeps))
        self.space.collision_slop = 1e-3 * self.robot_radius
        self.space.iterations = 10
        # Boxes first, as they always were: shape ids follow the order shapes are added.
        self._obstacles.move_to(self.space)
        self.bodies: list[pymunk.Body] = []
        for index, ((x, y, theta), (vx, vy, w)) in enumerate(zip(poses, velocities, strict=True)):
            body = pymunk.Body(1.0, float("inf"))
            body.position = (float(x), float(y))
            body.angle = float(theta)
            body.velocity = (float(vx), float(vy))
            body.angular_velocity = float(w)
            shape = pymunk.Circle(body, self.robot_radius)
            shape.friction = 0.0
            shape.elasticity = 0.0
            shape.collision_type = _ROBOT_COLLISION_TYPE
            shape.robot_index = index
            state = self._state[index]
            if state == _STOPPED:
                body.body_type = pymunk.Body.KINEMATIC
                body.velocity, body.angular_velocity = (0.0, 0.0), 0.0
            self.space.add(body, *(() if state == _REMOVED else (shape,)))
            self.bodies.append(body)
        # After the robots, so that a world without moving obstacles is built as it always was.
        self.moving_bodies: list[pymunk.Body] = []
        for index, radius in enumerate(self.moving.radius):
            body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
            shape = pymunk.Circle(body, float(radius))
            shape.collision_type = _MOVING_COLLISION_TYPE
            shape.moving_index = index
            self.space.add(body, shape)
            self.moving_bodies.append(body)
        # Rows of one array, zeroed with one assignment per step.
        self._hits = np.zeros((3, self.num_robots), dtype=np.int64)
        self._obstacle_hits, self._robot_hits, self._moving_hits = self._hits
        self._open_contacts = np.zeros(self.num_robots, dtype=np.int64)
        # Substeps run since the checkpoint (counted at the end of each step), and that count
        # at the end of the step in which a contact last ended: pymunk keeps an ended contact
        # cached for ``collision_persistence`` substeps.
        self._substep = 0
        self._last_separate = -self.space.collision_persistence - 1
        separate = _weak_callback(self, World._on_separate)
        self.space.on_collision(
            _ROBOT_COLLISION_TYPE,
            _OBSTACLE_COLLISION_TYPE,
            begin=_weak_callback(self, World._on_obstacle),
            separate=separate,
        )
        self.space.on_collision(
            _ROBOT_COLLISION_TYPE,
            _ROBOT_COLLISION_TYPE,
            begin=_weak_callback(self, World._on_robot),
            separate=separate,
        )
        if self.moving_bodies:
            self.space.on_collision(
                _ROBOT_COLLISION_TYPE,
                _MOVING_COLLISION_TYPE,
                begin=_weak_callback(self, World._on_moving),
                separate=separate,
            )
        self._buffer = pymunk.batch.Buffer()
        self._direct = DIRECT  # read once: a World keeps the path it was built for
        # pymunk's queues (vform_env.chipmunk.QUEUES), checked before each direct substep.
        self._queued = tuple(getattr(self.space, a) for a in QUEUES) if DIRECT else ()
        self._any_failed = bool(self._state.any())
        self._pose_data = batch_data(POSE_FIELDS, self._buffer) if DIRECT else None
        self._rows = self._batch_rows()
        # One record per body the batch API iterates (the static body included), per
        # substep. Each substep's write buffer wraps its row of the plan for the space's
        # lifetime; the plan is updated in place, and a write buffer must never share a
        # pymunk Buffer with reads, which would reallocate foreign memory.
        self._plan = np.zeros((self.substeps, self._num_records, 3))
        self._write_buffers = []
        self._writes = []  # per substep: (its float array's record, its pmBatchedData)
        for k in range(self.substeps):
            buffer = pymunk.batch.Buffer()
            buffer.set_float_buf(self._plan[k])
            self._write_buffers.append(buffer)
            if self._direct:
                self._writes.append((buffer._float_arr, batch_data(VELOCITY_FIELDS, buffer)))
        self._pose_index = (self._rows[:, None] * 3 + np.array([1, 2, 0])).ravel()
        self._moving_rows = self._record_rows(self.moving_bodies)
        self._checkpoint = (poses.copy(), velocities.copy(), self.steps, self._state.copy())
        self._logged = 0
        self._log_failures = []

    def _empty(self) -> None:
        """Takes every body and shape out of the space (at exit: :func:`_empty_live_worlds`)."""
        self._obstacles.move_to(None)
        space = self.space
        space.remove(*space.shapes, *space.bodies, *space.constraints)

    def _take_obstacles(self) -> None:
        """Takes a free set of this map's obstacle shapes (or a new one), given back to the
        map's pool when this World is dropped (:func:`vform_env.obstacle_shapes.take`)."""
        self._obstacles = take(self, self.grid, self._boxes, _OBSTACLE_COLLISION_TYPE)

    def _batch_rows(self) -> np.ndarray:
        """Where each robot's record sits in pymunk's batch iteration order."""
        return self._record_rows(self.bodies)

    def _record_rows(self, bodies: list[pymunk.Body]) -> np.ndarray:
        """Where each of ``bodies``' records sits in pymunk's batch iteration order."""
        self._buffer.clear()
        pymunk.batch.get_space_bodies(self.space, pymunk.batch.BodyFields.BODY_ID, self._buffer)
        ids = np.frombuffer(self._buffer.int_buf(), dtype=np.int64).tolist()
        self._num_records = len(ids)
        where = {body_id: row for row, body_id in enumerate(ids)}
        return np.array([where[body.id] for body in bodies], dtype=np.int64)

    def _on_obstacle(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data) -> None:
        for shape in arbiter.shapes:
            if shape.collision_type == _ROBOT_COLLISION_TYPE:
                self._obstacle_hits[shape.robot_index] += 1
                self._open_contacts[shape.robot_index] += 1

    def _on_robot(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data) -> None:
        for shape in arbiter.shapes:
            self._robot_hits[shape.robot_index] += 1
            self._open_contacts[shape.robot_index] += 1

    def _on_moving(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data) -> None:
        for shape in arbiter.shapes:
            if shape.collision_type == _ROBOT_COLLISION_TYPE:
                self._moving_hits[shape.robot_index] += 1
                self._open_contacts[shape.robot_index] += 1

    def _on_separate(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data) -> None:
        self._last_separate = self._substep
        for shape in arbiter.shapes:
            if shape.collision_type == _ROBOT_COLLISION_TYPE:
                self._open_contacts[shape.robot_index] -= 1

    @property
    def poses(self) -> np.ndarray:
        """``(N, 3)`` true poses ``[x, y, theta]`` (theta unwrapped)."""
        self._buffer.clear()
        if self._direct:
            lib.cpSpaceEachBody(self.space._space, GET_BODIES, self._pose_data)
        else:
            pymunk.batch.get_space_bodies(self.space, POSE_FIELDS, self._buffer)
        raw = np.frombuffer(self._buffer.float_buf(), dtype=np.float64)
        # Records are (angle, x, y); one gather reorders them to (x, y, angle) per robot.
        return raw.take(self._pose_index).reshape(self.num_robots, 3)

    @property
    def velocities(self) -> np.ndarray:
        """``(N, 3)`` world-frame velocities ``[vx, vy, w]`` at the end of the last substep."""
        self._buffer.clear()
        pymunk.batch.get_space_bodies(self.space, VELOCITY_FIELDS, self._buffer)
        raw = np.frombuffer(self._buffer.float_buf(), dtype=np.float64).reshape(-1, 3)
        return raw[self._rows]

    @property
    def moving_positions(self) -> np.ndarray:
        """``(M, 2)`` the moving obstacles' centres now (their paths' at ``steps * dt``)."""
        return self.moving.state(self.steps * self.dt)[0]

    @property
    def visible(self) -> np.ndarray:
        """``(N,)`` bool, whether each robot is in the world (not removed)."""
        return self._state != _REMOVED

    @property
    def failed(self) -> np.ndarray:
        """``(N,)`` bool, whether each robot has failed (stopped or removed)."""
        return self._state != _ALIVE

    def fail(self, robot: int, mode: str) -> None:
        """Robot ``robot`` fails now: ``"stop"`` freezes it where it is (an immovable obstacle),
        ``"remove"`` takes its disc out of the world. Its later commands are ignored."""
        if mode not in FAILURE_MODES:
            raise ValueError(f"failure mode must be one of {FAILURE_MODES}, got {mode!r}")
        if not 0 <= robot < self.num_robots or self._state[robot] != _ALIVE:
            raise ValueError(f"robot {robot} cannot fail: it does not exist or already failed")
        self._apply_failure(robot, FAILURE_MODES.index(mode) + 1)
        self._log_failures.append((self._logged, robot, int(self._state[robot])))

    def _apply_failure(self, robot: int, state: int) -> None:
        body = self.bodies[robot]
        self._state[robot] = state
        self._any_failed = True
        body.velocity, body.angular_velocity = (0.0, 0.0), 0.0
        if state == _STOPPED:
            body.body_type = pymunk.Body.KINEMATIC
        else:
            for shape in list(body.shapes):
                self.space.remove(shape)

    @property
    def touching(self) -> np.ndarray:
        """``(N,)`` whether each robot touches an obstacle or another robot now."""
        return self._open_contacts > 0

    @property
    def replay_steps(self) -> int:
        """Steps logged since the checkpoint: what a copy of this World replays."""
        return self._logged

    def _quiet(self) -> bool:
        """No contact open and none left in pymunk's cache: a rebuild changes no physics."""
        # _last_separate may be up to a step late, which only makes this stricter.
        persistence = self.space.collision_persistence
        return not self._open_contacts.any() and self._substep - self._last_separate > persistence

    def _grow_log(self) -> None:
        """Doubles the log: only while a contact outlasts ``rebase_after`` steps."""
        self._log_commands = np.concatenate((self._log_commands, np.zeros_like(self._log_commands)))
        self._log_headings = np.concatenate((self._log_headings, np.zeros_like(self._log_headings)))

    def step(self, commands: np.ndarray, headings: np.ndarray) -> StepContacts:
        """Advances one control period.

        Args:
            commands: ``(N, 3)`` body-frame commands ``[vx, vy, w]``.
            headings: ``(N,)`` current headings (``poses[:, 2]``, passed in so the caller's
                copy is reused instead of read back from pymunk).

        Returns:
            The contacts that began during the period.
        """
        self.advance(commands, headings)
        return StepContacts(
            self._obstacle_hits.copy(),
            self._robot_hits.copy(),
            self._open_contacts > 0,
            self._moving_hits.copy(),
        )

    def advance(self, commands: np.ndarray, headings: np.ndarray) -> np.ndarray:
        """:meth:`step` without building its result: returns ``(N,)`` the new contacts of
        every kind per robot (``obstacle + robot + moving`` of :class:`StepContacts`), a
        fresh array. The env's hot path."""
        commands = np.asarray(commands, dtype=float)
        if self._any_failed:  # a failed robot moves no more, whatever it is sent
            commands = np.where((self._state != _ALIVE)[:, None], 0.0, commands)
        headings = np.asarray(headings, dtype=float)
        if self._logged >= self.rebase_after and self._quiet():
            self._build(self.poses, self.velocities)
        logged = self._logged
        if logged == len(self._log_headings):
            self._grow_log()
        self._log_commands[logged] = commands
        self._log_headings[logged] = headings
        self._logged = logged + 1
        self._hits[:] = 0
        h = self.dt / self.substeps
        plan = self._plan
        velocity_plan(headings, commands, h, self._rows, plan)
        if self.moving_bodies:
            # On the path at this step, then the chord to where it is at the next one.
            now = self.moving.state(self.steps * self.dt)[0]
            chord = (self.moving.state((self.steps + 1) * self.dt)[0] - now) / self.dt
            for body, (x, y) in zip(self.moving_bodies, now, strict=True):
                body.position = (float(x), float(y))
            plan[:, self._moving_rows, :2] = chord
        self.steps += 1
        self._substep += self.substeps
        space = self.space
        if not self._direct:
            for buffer in self._write_buffers:
                pymunk.batch.set_space_bodies(space, VELOCITY_FIELDS, buffer)
                space.step(h)
            hits = self._hits
            return hits[0] + hits[1] + hits[2]
        cspace, queued = space._space, self._queued
        each_body, space_step = lib.cpSpaceEachBody, lib.cpSpaceStep
        for array, data in self._writes:
            # pymunk.batch.set_space_bodies, then Space.step: straight to Chipmunk while the
            # space has nothing queued that Space.step handles around cpSpaceStep (bodies to
            # check, shapes removed since the last step, deferred additions / removals,
            # post-step callbacks); the collision handlers run inside cpSpaceStep either way.
            array.num = 0
            each_body(cspace, SET_BODIES, data)
            if any(queued):
                space.step(h)
            else:
                space_step(cspace, h)
        hits = self._hits
        return hits[0] + hits[1] + hits[2]

    def __deepcopy__(self, memo: dict) -> World:
        """An independent World in the same state, stepping bit-identically to this one.

        Rebuilt from the checkpoint and the replayed log (see the module docstring): it owns
        its space, its batch buffers and scratch arrays, and its collision handlers are bound
        to it, so stepping either World never touches the other.

        Raises:
            RuntimeError: The replay does not reproduce this World, i.e. its bodies were
                moved other than by :meth:`step`.
        """
        clone = object.__new__(type(self))
        memo[id(self)] = clone
        for name in ("dt", "substeps", "robot_radius", "rebase_after", "num_robots", "moving"):
            setattr(clone, name, getattr(self, name))
        # Immutable: the map (a frozen GridMap) and the box corners built from it are shared;
        # the pymunk shapes are not (a shape belongs to one space): the clone takes a free set.
        clone.grid, clone._boxes = self.grid, self._boxes
        clone.num_obstacle_shapes = self.num_obstacle_shapes
        clone._take_obstacles()
        clone.space = None
        clone._log_commands = np.zeros_like(self._log_commands)
        clone._log_headings = np.zeros_like(self._log_headings)
        poses, velocities, clone.steps, state = self._checkpoint
        clone._state = state.copy()
        clone._build(poses, velocities)
        failures = list(self._log_failures)
        for step, (commands, headings) in enumerate(
            zip(self._log_commands[: self._logged], self._log_headings[: self._logged], strict=True)
        ):
            while failures and failures[0][0] == step:
                _, robot, code = failures.pop(0)
                clone.fail(robot, FAILURE_MODES[code - 1])
            clone.step(commands, headings)
        for _, robot, code in failures:  # failed after the last step
            clone.fail(robot, FAILURE_MODES[code - 1])
        same = (
            clone._logged == self._logged
            and np.array_equal(clone.poses, self.poses)
            and np.array_equal(clone.velocities, self.velocities)
            and np.array_equal(clone._open_contacts, self._open_contacts)
        )
        if not same:
            raise RuntimeError(
                "cannot copy this World: its bodies were changed other than by World.step()"
            )
        return clone
