"""What each robot measures of itself: its pose, with noise and sensor faults.

Each robot measures its own pose once per step (and at the reset); that one ``(N, 3)``
array (``env.measured_poses``) is all any policy learns of where the robots are: its
observation, ``infos`` ``pose``, the obstacle cells looked up around it, and, for the other
robots, their ``neighbour_poses`` (through the channel, :mod:`vform_env.channel`) and
``nearby_poses`` (and the nearby search itself), which are what each of those robots
measured of itself. The DMPC reads the same infos and gets nothing more. A measurement is,
per robot:

* ``true pose + noise + bias``, where the noise is Gaussian, drawn afresh for every robot
  and step when ``noise`` is on (``sigma_pos`` [map units], ``sigma_theta_deg`` [deg]:
  Table 1's 0.01 and 0.1 by default, any value ``>= 0``, up to 100x in the fault
  conditions), and the bias is a per-robot constant ``[bx, by, btheta]`` drawn at every
  reset from ``N(0, sensor_bias_pos^2)`` and ``N(0, sensor_bias_theta_deg^2)`` (zero when
  both are 0, the default; applied whether or not ``noise`` is on);
* or, with probability ``measurement_dropout`` per robot and step after the reset (the
  reset's measurement is always there), *missing*: the robot keeps its last measured pose
  (so do its observation, infos and what the others get of it), and
  ``infos[agent]["measurement_age"]`` is the number of steps since its last fresh
  measurement (0 when fresh). The age is in the infos for every policy; the observation
  vector's layout is unchanged.

Everything is drawn from the env's one generator, seeded by ``reset(seed=...)``, in a fixed
order: at the reset the bias ``(N, 3)`` (only if a bias is set), then at every measurement
the noise ``(N, 3)`` (only if ``noise``), then after a step the missing flags ``(N,)``
(only if ``measurement_dropout > 0``). Faults left at 0 draw nothing, so a run without them
is bit-identical to one before they existed, and a seed gives the same faults in every
process.
"""

from __future__ import annotations

import numpy as np

from vform_env.config import EnvConfig

__all__ = ["Sensors"]


class Sensors:
    """The robots' own-pose sensors: noise, bias, dropout, and the age of what they hold.

    Args:
        config: Supplies the noise deviations and the fault options.
        num_robots: N.
        noise: Whether the noise is on.
    """

    def __init__(self, config: EnvConfig, num_robots: int, noise: bool) -> None:
        self.noise = bool(noise)
        self._sigma = np.array(
            [config.sigma_pos, config.sigma_pos, np.deg2rad(config.sigma_theta_deg)]
        )
        self._bias_sigma = np.array(
            [
                config.sensor_bias_pos,
                config.sensor_bias_pos,
                np.deg2rad(config.sensor_bias_theta_deg),
            ]
        )
        self._biased = bool(self._bias_sigma.any())
        self._bias = np.zeros((num_robots, 3))
        self._dropout = float(config.measurement_dropout)
        #: ``(N,)`` steps since each robot's last fresh measurement.
        self.age = np.zeros(num_robots, dtype=np.int64)

    def reset(self, rng: np.random.Generator) -> None:
        """Draws the episode's biases (one ``(N, 3)`` standard normal draw, only if a bias
        is set), before the reset's measurement."""
        if self._biased:
            self._bias = rng.standard_normal(self._bias.shape) * self._bias_sigma

    def measure(
        self,
        true_poses: np.ndarray,
        last: np.ndarray | None,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """Every robot's measured pose now (and :attr:`age` updated).

        Draws, in this order: the noise ``(N, 3)`` (if ``noise``), then, after a step (not at
        a reset: ``last`` is ``None``), which measurements are missing ``(N,)`` (if
        ``measurement_dropout``); a missing one is ``last``'s row.
        """
        if not self.noise:
            measured = true_poses.copy()
        else:
            measured = true_poses + rng.standard_normal(true_poses.shape) * self._sigma
        if self._biased:
            measured += self._bias
        if last is None:  # the reset's measurement is always there
            self.age[:] = 0
        elif self._dropout > 0.0:
            missing = rng.random(len(measured)) < self._dropout
            measured[missing] = last[missing]
            self.age += 1
            self.age[~missing] = 0
        return measured
