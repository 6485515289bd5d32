"""Geometric flipper controller: a baseline and the data-collection driver.

It reads the height sequence M_t ahead of the front pivots and behind the rear pivots and points
each flipper pair just over the terrain it is about to meet: the world elevation φ of the flipper
line is the smallest that keeps the tip wheel ``clearance`` above every ground sample within
``reach`` of the pivot, i.e. φ = max_i atan2(h_i + clearance − z_pivot, d_i). Relative to the
chassis this gives θ_f = φ_f − θ_p and θ_r = φ_r + θ_p (conventions in ``pipeline.sim``), which
yields the classic rules: the front pair rises before a rising edge and rides the stair noses
aligned with the chassis once pitched (on a rising flight dipping at most ``flight_dip`` onto the
next nose: more would lift the weight off the tracks); it folds down onto the landing at a crest;
before a drop it is lowered (``drop``) to touch down first. A pitch guard pushes the rear pair down when the nose
rises beyond ``pitch_max``. ``FlipperRules`` computes these targets (the NMPC's flipper references
use them too); ``GeometricController`` tracks them by a P-law on the flipper rates,
ω = clip(K_p (θ_target − θ)), and drives at ``v_ref``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from omegaconf import DictConfig

from pipeline.sim.episode import Observation
from pipeline.sim.loop import Controller, Panel

if TYPE_CHECKING:  # the Rerun SDK loads with the recording, not with data generation's episodes
    from pipeline.tracking.rerun import Columns


@dataclass
class FlipperRules:
    angle_limit: float
    reach: float            # ground samples within this distance past a pivot count (m)
    pivot_x: float
    axle_below_com: float   # pivot axes lie this far below the chassis COM (m)
    clearance: float        # tip wheel above the ground samples (m)
    drop: float             # front target (tip down) before a drop, chassis level (rad)
    flight_dip: float       # on a rising flight the front pair dips at most this far below the chassis (rad)
    pitch_max: float        # pitch guard (rad)
    level_tolerance: float  # |θ_p| below this counts as level (rad)
    edge_tolerance: float   # height changes below this are flat (m)
    d_m: float
    _offsets: dict[int, np.ndarray] = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_config(cls, rules: DictConfig, robot: DictConfig, d_m: float) -> FlipperRules:
        """``rules``: a ``conf/flipper_rules`` entry."""
        deg = np.radians
        return cls(float(robot.limits.flipper_angle), float(robot.flipper.length + rules.reach_margin),
                   float(robot.flipper.pivot_x), float(robot.chassis.z_offset), float(rules.clearance),
                   float(deg(rules.drop_deg)), float(deg(rules.flight_dip_deg)), float(deg(rules.pitch_max_deg)),
                   float(deg(rules.level_tolerance_deg)), float(rules.edge_tolerance), d_m)

    def _pivots(self, state: np.ndarray) -> tuple[tuple[float, float], tuple[float, float]]:
        """(x offset from the COM, z) of the front and rear pivot axes."""
        z, pitch = float(state[1]), float(state[2])
        c, s = math.cos(pitch), math.sin(pitch)
        return ((self.pivot_x * c + self.axle_below_com * s, z + self.pivot_x * s - self.axle_below_com * c),
                (-self.pivot_x * c + self.axle_below_com * s, z + -self.pivot_x * s - self.axle_below_com * c))

    def offsets(self, n_m: int) -> np.ndarray:
        """Where the samples of M_t lie along the heading, relative to the COM: (−n_m … n_m)·d_m (read-only,
        made once per n_m: every cycle asks for them)."""
        if n_m not in self._offsets:
            offsets = np.arange(-n_m, n_m + 1) * self.d_m
            offsets.flags.writeable = False
            self._offsets[n_m] = offsets
        return self._offsets[n_m]

    def _past(self, xs: list[float], heights: list[float], x: float, z: float, outwards: float
              ) -> tuple[float, list[float]]:
        """(φ, their heights) over the samples within ``reach`` past a pivot at (x, z), outwards (+1 ahead of it,
        −1 behind): φ = max_i atan2(h_i + clearance − z, d_i), −inf where there are none. Only the indices
        that can lie there are visited (a sample's spacing either side), in plain floats: every cycle asks."""
        n_m = (len(xs) - 1) // 2
        near, far = sorted((x, x + outwards * self.reach))
        lo, hi = max(0, math.floor(near / self.d_m) + n_m - 1), min(len(xs), math.floor(far / self.d_m) + n_m + 2)
        phi, within = -math.inf, []
        for i in range(lo, hi):
            d = outwards * (xs[i] - x)
            if 0.0 < d <= self.reach:
                phi = max(phi, math.atan2(heights[i] + self.clearance - z, d))
                within.append(heights[i])
        return phi, within

    def targets(self, obs: Observation) -> tuple[float, float]:
        m, pitch = obs.height_sequence, float(obs.state[2])
        offsets = self.offsets((len(m) - 1) // 2)
        xs, heights = offsets.tolist(), m.tolist()
        (front_x, front_z), (rear_x, rear_z) = self._pivots(obs.state)
        phi_f, ahead = self._past(xs, heights, front_x, front_z, 1.0)
        phi_r, _ = self._past(xs, heights, rear_x, rear_z, -1.0)
        ground = float(np.interp(front_x, offsets, m))
        drop_ahead = min(ahead) < ground - self.edge_tolerance
        rise_ahead = max(ahead) > ground + self.edge_tolerance
        theta_f, theta_r = phi_f - pitch, phi_r + pitch
        if drop_ahead and abs(pitch) < self.level_tolerance:
            theta_f = min(theta_f, -self.drop)
        if rise_ahead and pitch > self.level_tolerance:  # on a rising flight: keep the weight on the tracks
            theta_f = max(theta_f, -self.flight_dip)
        if pitch > self.pitch_max:
            theta_r = min(theta_r, -(pitch - self.pitch_max) * 2.0)
        lim = self.angle_limit
        return min(max(theta_f, -lim), lim), min(max(theta_r, -lim), lim)


@dataclass
class GeometricController(Controller):
    rules: FlipperRules
    v_ref: float
    kp: float
    rate_limit: float
    targets: tuple[float, float] = (0.0, 0.0)  # this cycle's (θ_f, θ_r), for the recording

    panels = (Panel("/rules", "flipper targets θ_f, θ_r (rad)", "rules"),)

    @classmethod
    def from_config(cls, ctrl: DictConfig, robot: DictConfig, d_m: float) -> GeometricController:
        """``ctrl``: ``conf/controller/geometric.yaml`` (its ``rules``, ``v_ref``, ``kp``)."""
        return cls(FlipperRules.from_config(ctrl.rules, robot, d_m), float(ctrl.v_ref), float(ctrl.kp),
                   float(robot.limits.flipper_rate))

    def __call__(self, obs: Observation) -> np.ndarray:
        self.targets = self.rules.targets(obs)
        w = np.clip(self.kp * (np.array(self.targets) - obs.state[3:5]), -self.rate_limit, self.rate_limit)
        return np.array([self.v_ref, w[0], w[1]])

    def log(self, cols: Columns) -> None:
        """The targets the P-law tracked this cycle, beside the flipper angles of the task state."""
        cols.scalar("rules/theta_front_target", self.targets[0])
        cols.scalar("rules/theta_rear_target", self.targets[1])
