"""The report's sections, one per experiment: the comparison (Table II, Sec. V-D), the λ sweeps, the
generalisation course (Fig. 7), the loss ablation (Figs. 4–5), the PPO baseline's training and the
real-log IMU analysis (Fig. 8). Each takes its ``Source`` (or None: the section names the command
that produces it) and the paper's numbers to stand beside ours.
"""

import json
from typing import Any

from omegaconf import DictConfig

from pipeline.metrics.penalties import TERMS
from pipeline.params import STATE_NAMES
from pipeline.report.page import Section
from pipeline.results import read_metrics
from pipeline.tracking.discovery import Source, child_runs


def _missing(section: Section, command: str) -> Section:
    section.text(f"Not run yet: `{command}`.")
    return section


def comparison(src: Source | None, paper: DictConfig, client, exp_id: str, regulator: str) -> tuple[Section, dict]:
    """``regulator``: who answered the adaptive NMPC's prompts, in words."""
    s = Section("Comparison across terrains (Sec. V-D, Table II, eq. 20)")
    if src is None:
        return _missing(s, "python -m pipeline +experiment=compare"), {}
    summary = json.loads((src.directory / "comparison.json").read_text())
    s.text(f"The language-guided NMPC (nmpc_adaptive) here is guided by {regulator}.")
    s.text(f"Source: {src.line()}. Penalties are means over repeats; lower is better. *paper*: each indicator "
           "min–max normalised across the compared methods within a terrain (the paper's reading; a tie is 0); "
           "*physical*: each indicator divided by a fixed reference scale (`compare.scales`), comparable when "
           "methods change. The paper's Table II values stand beside ours (its PPO and NMPCs, its simulator).")
    rows = []
    for terrain, methods in summary["terrains"].items():
        for method, r in methods.items():
            theirs = paper.table_ii.get(terrain, {}).get(method)
            rows.append([terrain, method, *[r[f"{t}_paper"] for t in TERMS],
                         " / ".join(f"{v:.3g}" for v in theirs) if theirs is not None else "–",
                         r["aggregate_physical"], r["success_rate"], r["repeats"]])
    s.table(["terrain", "method", "Stability", "Swing", "Shock", "aggregate", "paper S / Sw / Sh",
             "aggregate (physical)", "success", "repeats"], rows)
    imp = summary["improvement_pct"].get("nmpc_adaptive", {})
    if imp:
        claims = [f"{imp[m]:+.0f} % over {m} (paper: {paper.improvement_pct[m]:+d} %)" if m in paper.improvement_pct
                  else f"{imp[m]:+.0f} % over {m}" for m in imp if imp[m] is not None]
        s.text("The adaptive NMPC's mean aggregate penalty (paper normalisation) changes by " + "; ".join(claims)
               + " — positive is an improvement.")
    s.table(["method", "mean aggregate (paper)", "mean aggregate (physical)", "adaptive's improvement over it",
             "paper's improvement"],
            [[m, v, summary["aggregate_physical"][m], f"{imp[m]:.0f} %" if imp.get(m) is not None else "–",
              f"{paper.improvement_pct[m]} %" if m in paper.improvement_pct else "–"]
             for m, v in summary["aggregate"].items()])
    s.figures_present(src.directory, (("penalties_paper.png", "Penalties per terrain, paper normalisation"),
                                      ("penalties_physical.png", "Penalties per terrain, physical normalisation"),
                                      ("raw_indicators.png", "Raw indicators (means over repeats)")))
    jobs = child_runs(client, exp_id, src.run_id)
    runs_csv = src.directory / "runs.csv"
    provenance: dict = {"run_id": src.run_id, "config_hash": src.config_hash, "directory": src.where}
    if jobs and runs_csv.exists():
        import pandas as pd

        per: dict = {}
        for _, r in pd.read_csv(runs_csv).iterrows():
            run_id, chash = jobs.get(str(src.directory.parent / str(r["job"])), ("?", "?"))
            per.setdefault(r["terrain"], {}).setdefault(r["method"], []).append(
                {"run_id": run_id, "config_hash": chash, "repeat": int(r["repeat"])})
        provenance["runs"] = per
    return s, {**summary, "provenance": provenance}


def best_trials(found: list[Source]) -> list[tuple[Source, Any, Any]]:
    """(sweep, its jobs on the terrain, the best job) per terrain, from the newest sweep of each terrain."""
    import pandas as pd

    best, seen = [], set()
    for src in found:
        jobs = pd.read_csv(src.directory / "summary.csv")
        for terrain, group in jobs.groupby("terrain"):
            if terrain not in seen:
                seen.add(terrain)
                best.append((src, group, group.loc[group.sweep_objective.idxmin()]))
    return best


def sweep(found: list[Source], compare_src: Source | None) -> Section:
    s = Section("λ sweeps: the black-box upper bound for adaptation (grid and Optuna)")
    if not found:
        return _missing(s, "python -m pipeline +experiment=sweep_optuna terrain=stairs_down")
    import pandas as pd

    s.text("Each sweep holds one λ per run (the fixed NMPC) and minimises `sweep_objective` = the run's physical "
           "penalty + `compare.failure_cost` if it fails. Beside the best λ: the language-guided controller's and "
           "the paper-default fixed NMPC's mean objective on the same terrain (from the comparison).")
    runs = pd.read_csv(compare_src.directory / "runs.csv") if compare_src else pd.DataFrame()
    rows = []
    for src, group, best in best_trials(found):
        terrain = best.terrain
        lam = ", ".join(f"{k}={float(v):.3g}" for k, v in (o.removeprefix("controller.params.").split("=")
                                                           for o in str(best.overrides).split()
                                                           if o.startswith("controller.params.")))
        kind = "optuna" if (src.directory / "optimization_results.yaml").exists() else "grid"

        def mean_of(method: str, terrain=terrain) -> float | None:
            sel = runs[(runs.method == method) & (runs.terrain == terrain)] if len(runs) else runs
            return float(sel.sweep_objective.mean()) if len(sel) and "sweep_objective" in sel else None

        rows.append([terrain, kind, len(group), float(best.sweep_objective), lam, mean_of("nmpc_adaptive"),
                     mean_of("nmpc_fixed"), f"`{src.run_id}` / `{src.config_hash}`"])
    s.table(["terrain", "search", "runs", "best objective", "best λ", "adaptive (language)", "fixed (paper λ)",
             "MLflow parent / config hash"], rows)
    return s


def generalization(src: Source | None, paper: DictConfig) -> Section:
    s = Section("Generalisation: one course, several heights (Sec. V-E, Fig. 7)")
    if src is None:
        return _missing(s, "python -m pipeline stage=generalize")
    rows = json.loads((src.directory / "per_height.json").read_text())
    m = read_metrics(src.directory)
    s.text(f"Source: {src.line()}. Controller `{m.get('controller')}`, success {m.get('success')}, "
           f"{m.get('heights_passed')} of {len(rows)} heights passed. Paper: {paper.generalize}.")
    s.table(["height (m)", "passed", "Stability", "Swing", "Shock", "aggregate", "max |pitch| (rad)",
             "max |a_z| (m/s²)"],
            [[r["height_m"], r["passed"], r["stability_physical"], r["swing_physical"], r["shock_physical"],
              r["aggregate_physical"], r["max_abs_pitch"], r["max_abs_az"]] for r in rows])
    s.figure(src.directory / "generalize.png", "Trajectory, flipper angles, pitch and λ per height (Fig. 7)")
    return s


def ablation(src: Source | None, paper: DictConfig) -> Section:
    s = Section("Neural kinematics: loss ablation (Sec. V-C, Table I, Figs. 4–5)")
    if src is None:
        return _missing(s, "python -m pipeline stage=ablation")
    m = read_metrics(src.directory)
    s.text(f"Source: {src.line()}. RMSE at step 10 of open-loop windows (mean over seeds). Paper: {paper.ablation}.")
    s.table(["component", "Type 1", "Type 2", "Type 3", "commanded kinematics"],
            [[c, *[m.get(f"rmse_{c}_step10_type{t}") for t in (1, 2, 3)], m.get(f"rmse_{c}_step10_kinematic")]
             for c in STATE_NAMES])
    s.figures_present(src.directory, (("rmse_per_step.png", "Per-step RMSE ± std by loss type (Fig. 5)"),
                                      ("trajectories_3x3.png", "Predicted vs. ground truth, three windows per type "
                                                               "(Fig. 4)")))
    return s


def ppo(src: Source | None) -> Section:
    s = Section("PPO baseline training (stable-baselines3, FTR-Bench reward)")
    if src is None:
        return _missing(s, "python -m pipeline stage=train_ppo")
    m = read_metrics(src.directory)
    s.text(f"Source: {src.line()}. {m.get('timesteps')} environment steps; last 20 episodes: mean return "
           f"{m.get('ppo.ep_return_mean', float('nan')):.3g}, success {m.get('ppo.success_rate', float('nan')):.2f}.")
    s.figures_present(src.directory, (("learning_curve.png", "PPO learning curve"),))
    return s


def imu(src: Source | None) -> Section:
    s = Section("Real-log IMU analysis (Sec. V-F, Fig. 8)")
    if src is None:
        return _missing(s, "python -m pipeline stage=imu")
    m = read_metrics(src.directory)
    s.text(f"Source: {src.line()}. Log `{m.get('log')}`; the speed is a qualitative indicator, as in the paper.")
    keys = ("duration_s", "impact_count", "residual_rms_g", "residual_smoothed_max_g", "speed_mean_ms",
            "speed_rmse_vs_reference_ms")
    s.table(["quantity", "value"], [[k, m.get(k)] for k in keys if k in m])
    for png in sorted(src.directory.glob("*.png")):
        s.figure(png, "Acceleration-magnitude residual and IMU-integrated speed (Fig. 8)")
    return s


