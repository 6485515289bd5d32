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

from dataclasses import dataclass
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

    @classmethod
    def from_config(cls, rules: DictConfig, robot: DictConfig, d_m: float) -> FlipperRules:
        """``rules``: a ``conf/flipper_rules`` entry."""
        deg = np.radians
        return cls(float(robot.limits.flipper_angle), float(robot.flipper.length + rules.reach_margin),
                   float(robot.flipper.pivot_x), float(robot.chassis.z_offset), float(rules.clearance),
                   float(deg(rules.drop_deg)), float(deg(rules.flight_dip_deg)), float(deg(rules.pitch_max_deg)),
                   float(deg(rules.level_tolerance_deg)), float(rules.edge_tolerance), d_m)

    def _pivots(self, state: np.ndarray) -> list[tuple[float, float]]:
        """(x offset from the COM, z) of the front and rear pivot axes."""
        z, pitch = state[1], state[2]
        c, s = np.cos(pitch), np.sin(pitch)
        out = []
        for sign in (1, -1):
            out.append((sign * self.pivot_x * c + self.axle_below_com * s,
                        z + sign * self.pivot_x * s - self.axle_below_com * c))
        return out

    def offsets(self, n_m: int) -> np.ndarray:
        """Where the samples of M_t lie along the heading, relative to the COM: (−n_m … n_m)·d_m."""
        return np.arange(-n_m, n_m + 1) * self.d_m

    def targets(self, obs: Observation) -> tuple[float, float]:
        m, pitch = obs.height_sequence, obs.state[2]
        offsets = self.offsets((len(m) - 1) // 2)
        (front_x, front_z), (rear_x, rear_z) = self._pivots(obs.state)
        # both pivots at once (rows: front, rear): the distance of each sample past the pivot, outwards
        d = np.array([[1.0], [-1.0]]) * (offsets - np.array([[front_x], [rear_x]]))
        window = (d > 0) & (d <= self.reach)
        elevation = np.arctan2(m + self.clearance - np.array([[front_z], [rear_z]]), d)
        phis = np.where(window, elevation, -np.inf).max(axis=1).tolist()
        ahead, ground = m[window[0]], np.interp(front_x, offsets, m)
        drop_ahead = bool(ahead.min() < ground - self.edge_tolerance)
        rise_ahead = bool(ahead.max() > ground + self.edge_tolerance)
        theta_f, theta_r = phis[0] - pitch, phis[1] + pitch
        if drop_ahead and abs(pitch) < self.level_tolerance:
            theta_f = min(theta_f, -self.drop)
        if rise_ahead and pitch > self.level_tolerance:  # on a rising flight: keep the weight on the tracks
            theta_f = max(theta_f, -self.flight_dip)
        if pitch > self.pitch_max:
            theta_r = min(theta_r, -(pitch - self.pitch_max) * 2.0)
        lim = self.angle_limit
        return min(max(float(theta_f), -lim), lim), min(max(float(theta_r), -lim), lim)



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
