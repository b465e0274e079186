"""Bird's-eye pictures of a TE-planner run and the TE-per-game-level plot (the paper's figure 1).

``record_run`` drives the TE planner closed loop (non-reactive) through a scenario and keeps every step's report;
``draw_frame`` draws one step: the map (drivable area, lanes, crosswalks), the agents (frozen ones hatched), the ego,
its candidates (grey) and the chosen trajectory (red), and the agents' predicted futures coloured by their TE;
``te_levels_plot`` shows the mean TE of the decoded agents per game level over the run.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import List, Sequence

import numpy as np

from nuplan_te_planner.control import PACIFICA
from nuplan_te_planner.planner import PlanReport
from nuplan_te_planner.runner.planners import TEPlannerAdapter
from nuplan_te_planner.runner.simulation import RunHistory, run
from nuplan_te_planner.scenarios.scenario import Scenario
from nuplan_te_planner.scoring.geometry import box_corners


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as error:  # pictures are optional: say how to get them
        raise ImportError("pictures need matplotlib: pip install 'nuplan_te_planner[viz]'") from error
    return plt


class _Recorder(TEPlannerAdapter):
    def __init__(self, inner: TEPlannerAdapter) -> None:
        super().__init__(inner.planner)
        self.reports: List[PlanReport] = []
        self.steps: List[int] = []

    def plan(self, scene, step):
        trajectory = super().plan(scene, step)
        self.reports.append(self.last_report)
        self.steps.append(step)
        return trajectory


@dataclass
class RecordedRun:
    history: RunHistory
    steps: List[int] = field(default_factory=list)
    reports: List[PlanReport] = field(default_factory=list)


def record_run(scenario: Scenario, planner: TEPlannerAdapter, challenge: str = "closed_loop_nonreactive_agents"):
    recorder = _Recorder(planner)
    history = run(scenario, recorder, challenge)
    return RecordedRun(history, recorder.steps, recorder.reports)


def draw_frame(recorded: RecordedRun, index: int, path: str, radius_m: float = 30.0) -> None:
    """One step of the run as a PNG at ``path``."""
    plt = _pyplot()
    from matplotlib.patches import Polygon

    history, scenario = recorded.history, recorded.history.scenario
    step = recorded.steps[index]
    report = recorded.reports[index]
    k = step - scenario.start_step
    ego = history.ego.pose[0, k]
    fig, ax = plt.subplots(figsize=(7, 7), dpi=110)
    m = scenario.map
    for ring in _rings(m.drivable_area):
        ax.add_patch(Polygon(ring, closed=True, facecolor="#e6e6e6", edgecolor="none", zorder=0))
    for ring in _rings(m.crosswalks):
        ax.add_patch(Polygon(ring, closed=True, facecolor="none", edgecolor="#9a9a9a", hatch="///", zorder=1))
    for i in range(len(m.lanes)):
        line = m.lanes.centerlines.element(i)
        ax.plot(line[:, 0], line[:, 1], color="#b5b5b5", lw=0.6, ls="--", zorder=1)
    # predicted futures coloured by TE (last level), frozen agents hatched
    cmap = plt.get_cmap("viridis")
    entropy = report.agent_entropy[-1] if report.agent_entropy.size else np.zeros(0)
    te_of = dict(zip(report.agent_tokens, entropy))
    frozen_of = dict(zip(report.agent_tokens, report.frozen_after_level))
    scale = max(float(np.max(entropy)) if len(entropy) else 1.0, 1e-6)
    for token, future in zip(report.forecast_tokens, report.forecast_pose):
        if token in te_of:
            color = cmap(min(te_of[token] / scale, 1.0))
            for mode in future:
                ax.plot(mode[:, 0], mode[:, 1], color=color, lw=1.0, alpha=0.8, zorder=3)
    agents = scenario.agents
    for a in range(len(agents)):
        pose = history.agent_pose[k, a]
        corners = box_corners(pose[:2], pose[2], agents.size[step, a, 0], agents.size[step, a, 1])
        frozen = frozen_of.get(agents.track_tokens[a], -1) >= 0
        ax.add_patch(
            Polygon(
                corners,
                closed=True,
                facecolor="#4a78c2",
                edgecolor="black",
                lw=0.5,
                hatch="xx" if frozen else None,
                zorder=4,
            )
        )
    for candidate in report.candidate_poses:
        ax.plot(candidate[:, 0], candidate[:, 1], color="#7f7f7f", lw=0.6, alpha=0.6, zorder=2)
    if 0 <= report.chosen < len(report.candidate_poses):
        chosen = report.candidate_poses[report.chosen]
        ax.plot(chosen[:, 0], chosen[:, 1], color="#d62728", lw=2.0, zorder=5)
    center = PACIFICA.center_pose(ego)[:2]
    ax.add_patch(
        Polygon(
            box_corners(center, ego[2], PACIFICA.length_m, PACIFICA.width_m),
            closed=True,
            facecolor="#d62728",
            edgecolor="black",
            lw=0.8,
            zorder=6,
        )
    )
    ax.set_xlim(ego[0] - radius_m, ego[0] + radius_m)
    ax.set_ylim(ego[1] - radius_m, ego[1] + radius_m)
    ax.set_aspect("equal")
    ax.set_title(f"{scenario.token}  t={k * 0.1:.1f} s  {report.decision}  decodes={report.agent_decodes}", fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, scale))
    fig.colorbar(sm, ax=ax, fraction=0.04, label="Trajectory Entropy (last level); hatched = frozen")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def te_levels_plot(recorded: RecordedRun, path: str) -> None:
    """Mean TE of the decoded agents per game level over the run."""
    plt = _pyplot()
    reports = [r for r in recorded.reports if r.agent_entropy.size]
    if not reports:
        raise ValueError("the run has no model outputs to plot")
    levels = reports[0].agent_entropy.shape[0]
    t = (np.array(recorded.steps[: len(reports)]) - recorded.history.scenario.start_step) * 0.1
    fig, ax = plt.subplots(figsize=(7, 3.5), dpi=110)
    for level in range(levels):
        mean = [float(np.mean(r.agent_entropy[level])) for r in reports]
        ax.plot(t, mean, label=f"level {level}")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("mean TE of decoded agents")
    ax.set_yscale("log")
    ax.legend()
    ax.set_title(recorded.history.scenario.token, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def render(recorded: RecordedRun, out: str, every_s: float = 3.0, gif: bool = False) -> List[str]:
    """PNG frames every ``every_s`` seconds (and an optional GIF of all steps) plus the TE plot; returns the paths."""
    os.makedirs(out, exist_ok=True)
    token = recorded.history.scenario.token.replace("/", "__")  # recorded-log tokens hold slashes
    paths = []
    stride = max(int(round(every_s / 0.1)), 1)
    for index in range(0, len(recorded.steps), stride):
        path = os.path.join(out, f"{token}_{index:03d}.png")
        draw_frame(recorded, index, path)
        paths.append(path)
    te_path = os.path.join(out, f"{token}_te_levels.png")
    te_levels_plot(recorded, te_path)
    paths.append(te_path)
    if gif:
        paths.append(_gif(recorded, os.path.join(out, f"{token}.gif")))
    return paths


def _gif(recorded: RecordedRun, path: str, stride: int = 5) -> str:
    from PIL import Image

    frames = []
    tmp = path + ".frame.png"
    for index in range(0, len(recorded.steps), stride):
        draw_frame(recorded, index, tmp)
        frames.append(Image.open(tmp).convert("P"))
    os.remove(tmp)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(100 * stride), loop=0)
    return path


def _rings(polylines) -> Sequence[np.ndarray]:
    return [polylines.element(i) for i in range(len(polylines))]


__all__ = ["RecordedRun", "draw_frame", "record_run", "render", "te_levels_plot"]
