"""One set of physical rules: what the gait NLP designs for, what the robot simulator calls a fall.

Both sides read their numbers from :data:`RULES` (a frozen :class:`PhysicalRules`) and from
:class:`shared.robot_model.AmberParams` (friction coefficient, torque and joint limits, the one
source of the robot's parameters):

* the NLP (:mod:`services.optimizer_worker.collocation`, defaults of
  :class:`shared.schemas.gait.SolverOptions`): friction ``|f_x| <= mu_design f_z`` with
  ``mu_design = mu_design_fraction * mu`` on the stance force and the impact impulse, normal force
  ``f_z >= min_normal_force_n``, swing-toe clearance ``h(tau) >= c 4 tau (1 - tau)`` with
  ``c = swing_clearance_m``, the joint and torque limits of ``AmberParams``;
* the 1 kHz robot simulator (:class:`shared.robot_sim.SimOptions` defaults) and the verifier's
  forward simulation (:class:`services.optimizer_worker.simulate.FallLimits`): a slip is a stance
  force outside ``mu`` for ``slip_time_s``, a lift-off is ``f_z <= 0``, a scuff is the swing toe
  ``max_scuff_depth_m`` into the ground before mid-step, a fall is the hip below
  ``min_hip_height_m``, the torso pitched beyond ``max_pitch_rad`` or a knee below the ground;
  torques are clipped at the same limit.

So every design rule lies strictly inside its fall rule (:meth:`PhysicalRules.margins`, tested):
what the NLP allows the simulator accepts with a margin, and a gait the simulator would drop is
one the NLP never designs. The gait certificate
(:mod:`services.optimizer_worker.certify`) measures each gait's actual margins. The README's
"One set of physical rules" table lists them side by side.
"""

from __future__ import annotations

from dataclasses import dataclass

from shared.robot_model import AmberParams


@dataclass(frozen=True)
class PhysicalRules:
    """Design rules of the NLP and fall rules of the simulators (SI units).

    Attributes:
        mu_design_fraction: the NLP's design friction coefficient as a fraction of ``mu`` [-].
        min_normal_force_n: the NLP's smallest stance normal force [N].
        swing_clearance_m: peak of the NLP's swing-toe clearance profile [m].
        liftoff_normal_force_n: the simulator's lift-off: a stance normal force at or below this
            [N].
        slip_time_s: the simulator's slip: a stance force outside the cone this long [s].
        max_scuff_depth_m: the simulator's scuff: the swing toe this deep before mid-step [m].
        min_hip_height_m: the simulators' fall: the hip below this height [m].
        max_pitch_rad: the simulator's fall: the torso pitched beyond this [rad].
        min_knee_height_m: the simulator's fall: a knee below this height [m].
        min_design_hip_height_m: the hip height the certificate asks of a gait (a margin of
            5 cm over ``min_hip_height_m``) [m].
    """

    mu_design_fraction: float = 0.8
    min_normal_force_n: float = 10.0
    swing_clearance_m: float = 0.015
    liftoff_normal_force_n: float = 0.0
    slip_time_s: float = 0.005
    max_scuff_depth_m: float = 0.02
    min_hip_height_m: float = 0.45
    max_pitch_rad: float = 1.0
    min_knee_height_m: float = 0.0
    min_design_hip_height_m: float = 0.5

    def mu_design(self, params: AmberParams) -> float:
        """The default design friction coefficient ``mu_design_fraction * mu`` [-]."""
        return self.mu_design_fraction * params.friction_coefficient

    def margins(self, params: AmberParams) -> dict[str, float]:
        """Margin of each design rule inside its fall rule (every value is > 0).

        Keys name the rule; values are in the rule's unit: friction ``mu - mu_design`` [-],
        normal force [N], swing-toe height (the clearance peak above the scuff depth) [m],
        hip height [m].
        """
        return {
            "friction coefficient mu - mu_design [-]": params.friction_coefficient
            - self.mu_design(params),
            "normal force [N]": self.min_normal_force_n - self.liftoff_normal_force_n,
            "swing-toe height at mid-swing [m]": self.swing_clearance_m + self.max_scuff_depth_m,
            "hip height [m]": self.min_design_hip_height_m - self.min_hip_height_m,
        }


#: The project's rules (the defaults of the NLP's options and of the simulators' fall checks).
RULES = PhysicalRules()
