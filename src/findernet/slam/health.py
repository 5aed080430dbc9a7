"""Odometry health: each odometry step checked against speed, turn-rate and residual bounds, suspect steps grouped
into segments for the report."""

from __future__ import annotations

import numpy as np

from findernet.geometry import pose_error
from findernet.odometry import OdometryHealthConfig


class OdometryHealth:
    """Checks each odometry step against an ``OdometryHealthConfig`` and groups suspect steps into segments."""

    def __init__(self, config: OdometryHealthConfig = OdometryHealthConfig()):
        self.config = config
        self.suspect: list[dict] = []  # one per suspect step: frame, reasons and the measured values

    def check(self, frame: int, previous: np.ndarray, pose: np.ndarray, dt: float, residual_m: float | None) -> None:
        """Record the step from ``previous`` to ``pose`` (frame ``frame``, ``dt`` seconds) if it is suspect."""
        c = self.config
        step_m, turn_deg = pose_error(pose, previous)
        speed, turn_rate = (step_m / dt, turn_deg / dt) if dt > 0 else (None, None)
        reasons = [
            name
            for name, value, bound in (
                ("speed", speed, c.max_speed_mps),
                ("turn_rate", turn_rate, c.max_turn_rate_dps),
                ("residual", residual_m, c.max_residual_m),
            )
            if value is not None and value > bound
        ]
        if reasons:
            self.suspect.append(
                {
                    "frame": frame,
                    "reasons": reasons,
                    "step_m": step_m,
                    "speed_mps": speed,
                    "turn_rate_dps": turn_rate,
                    "residual_m": residual_m,
                }
            )

    def segments(self) -> list[dict]:
        """Suspect steps at most ``merge_gap`` frames apart, as segments; residual-only segments need
        ``min_residual_steps`` steps (one large residual can be a view change)."""
        groups: list[list[dict]] = []
        for step in self.suspect:
            if groups and step["frame"] - groups[-1][-1]["frame"] <= self.config.merge_gap:
                groups[-1].append(step)
            else:
                groups.append([step])
        segments = []
        for steps in groups:
            reasons = sorted({r for s in steps for r in s["reasons"]})
            if reasons == ["residual"] and len(steps) < self.config.min_residual_steps:
                continue
            segments.append(
                {
                    "first_frame": steps[0]["frame"],
                    "last_frame": steps[-1]["frame"],
                    "reasons": reasons,
                    "n_steps": len(steps),
                    **{
                        f"max_{key}": max((s[key] for s in steps if s[key] is not None), default=None)
                        for key in ("step_m", "speed_mps", "turn_rate_dps", "residual_m")
                    },
                }
            )
        return segments

    def report(self) -> dict:
        """The report.json ``odometry_health`` entry."""
        segments = self.segments()
        return {
            "status": "degraded" if segments else "ok",
            "n_suspect_steps": sum(s["n_steps"] for s in segments),
            "suspect_segments": segments,
            "bounds": self.config.to_dict(),
            "convention": "a step (frame k-1 -> k) is suspect beyond a bound; frames are scan indices",
        }
