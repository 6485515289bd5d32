"""The report's sections, one per experiment: the comparison (Table II, Sec. V-D), the λ sweeps, the
generalisation course (Fig. 7), the loss ablation (Figs. 4–5), the PPO baseline's training and the
real-log IMU analysis (Fig. 8). Each takes its ``Source`` (or None: the section names the command
that produces it) and the paper's numbers to stand beside ours.
"""

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.kinematics.figures import variant_name
from pipeline.metrics.breakdown import gap_cell
from pipeline.metrics.penalties import TERMS, physical_terms
from pipeline.metrics.statistics import verdict
from pipeline.params import STATE_NAMES
from pipeline.report.page import Section, fmt
from pipeline.results import (
    Update,
    answer_counts,
    llm_keys,
    override_values,
    read_metrics,
    read_updates,
    split_overrides,
)
from pipeline.specs import build_spec
from pipeline.tracking.discovery import Source


@dataclass(frozen=True)
class FtrBench:
    """The PPO baseline's source as the paper names it (FTR-Bench, Isaac Sim)."""

    steps: str
    network: str
    simulator: str


@dataclass(frozen=True)
class PaperClaims:
    """``report.paper``: the paper's own numbers and statements, shown beside ours where it gives them."""

    table_ii: dict[str, dict[str, tuple[float, float, float]]]  # terrain → method → [Stability, Swing, Shock]
    improvement_pct: dict[str, float]  # Sec. V-D: the adaptive NMPC's aggregate improvement over a method
    ablation: str
    generalize: str
    ftr_bench: FtrBench

    @classmethod
    def from_config(cls, paper: Mapping[str, Any]) -> "PaperClaims":
        """``paper``: ``cfg.report.paper``."""
        return build_spec(cls, paper, "report.paper")


def _missing(section: Section, command: str) -> Section:
    section.text(f"Not run yet: `{command}`.")
    return section


ATTRIBUTION = {"nmpc_freeze_only": "the adaptive controller's instructions and freezes, no edits (an empty rule table)",
               "nmpc_oracle_ascend": "the fixed NMPC with the ascend class's λ from the start (no switching)",
               "nmpc_oracle_descend": "the fixed NMPC with the descend class's λ from the start (no switching)",
               "geometric": "the geometric flipper controller (a baseline outside the paper's table)"}


def _interval(stat: dict | None, unit: str = "") -> str:
    """A mean with its 90 % interval, as a table cell."""
    if not stat:
        return "–"
    lo, hi = stat["ci90"]
    return f"{stat['mean']:+.1f}{unit} [{lo:+.1f}, {hi:+.1f}]" if unit else \
        f"{stat['mean']:.3f} [{lo:.3f}, {hi:.3f}]"


def comparison(src: Source | None, paper: PaperClaims, regulator: str, rows: str) -> tuple[Section, dict]:
    """``regulator``: who answered the adaptive NMPC's prompts, in words; ``rows``: the ledger rows of its
    episodes."""
    s = Section("Comparison across terrains (Sec. V-D, Table II, eq. 20)")
    if src is None:
        return _missing(s, "python -m pipeline +experiment=compare"), {}
    import pandas as pd

    summary = json.loads((src.directory / "comparison.json").read_text())
    runs = pd.read_csv(src.directory / "runs.csv")
    stats = summary["statistics"]
    n = stats["repeats_per_cell"]
    s.text(f"The language-guided NMPC (nmpc_adaptive) here is guided by {regulator}.")
    if excluded := summary.get("excluded_degraded"):
        s.text(f"**Left out: {len(excluded)} degraded episode(s)**, whose regulator failed (a transport error or "
               "a refused key: λ_{t−1} kept, so not the method named), with their repeats' pairs: "
               + ", ".join(f"{e['terrain']}/{e['method']} repeat {e['repeat']} ({e['adapt_errors']} error(s))"
                           for e in excluded) + ".")
    s.text(f"Source: {src.line(rows)}. {n} repeats per terrain and method; repeat r of every method "
           "runs on the same episode seed (sensor noise, start pose), so methods are compared on paired seeds. "
           "Penalties are means over repeats; lower is better. *physical*: each indicator divided by a fixed "
           "reference scale (`compare.scales`), with its 90 % paired-bootstrap interval "
           f"({stats['interval']}); *paper*: each indicator min–max normalised within a terrain over the paper's "
           f"three methods ({', '.join(summary['paper_methods'])}; a min–max of means, no interval), the other "
           "rows in physical units only. The paper's Table II values stand beside ours.")
    rows = []
    for terrain, methods in summary["terrains"].items():
        for method, r in methods.items():
            theirs = paper.table_ii.get(terrain, {}).get(method)
            lo, hi = r["ci90"].get("aggregate_physical", [None, None])
            rows.append([terrain, method, *[r[f"{t}_paper"] if r[f"{t}_paper"] is not None else "–" for t in TERMS],
                         " / ".join(f"{v:.3g}" for v in theirs) if theirs is not None else "–",
                         f"{r['aggregate_physical']:.3f} [{lo:.3f}, {hi:.3f}]" if lo is not None
                         else f"{r['aggregate_physical']:.3f}", r["success_rate"], r["repeats"]])
    s.table(["terrain", "method", "Stability", "Swing", "Shock", "aggregate", "paper S / Sw / Sh",
             "aggregate (physical) [90 % CI]", "success", "repeats"], rows)
    imp = stats["improvement_physical_pct"]
    for m, claim in paper.improvement_pct.items():
        got = imp.get(f"nmpc_adaptive_vs_{m}")
        if got is None:
            continue
        where = verdict(float(claim), got["ci90"])
        s.text(f"Paper claim, adaptive vs {m}: the physical aggregate is {_interval(got, ' %')} lower here "
               f"({got['n_pairs']} pairs; positive: adaptive better). The paper's +{claim:g} % is **{where} the "
               "interval**: "
               + ("reproduced." if where == "inside" else "not reproduced." if where == "above" else
                  "the effect here is larger than the paper's.")
               + f" Paper normalisation, point estimate: {summary['improvement_pct']['nmpc_adaptive'][m]:+.0f} %.")
    s.text("Attribution: each row against the paper-default fixed NMPC, and the adaptive controller against it — "
           "the freezes' cost (freeze-only vs fixed), the edits' value (adaptive vs freeze-only) and switching "
           "online against holding one class's λ (adaptive vs the oracles). Read success first: a run that stalls "
           "stops collecting maxima where it stalled, so a failing row's penalty looks low.")
    success = {m: sum(rows[m]["success_rate"] for rows in summary["terrains"].values() if m in rows)
               / sum(m in rows for rows in summary["terrains"].values()) for m in stats["aggregate_physical"]}
    s.table(["method", "what it is", "success", "aggregate (physical) [90 % CI]",
             "improvement over nmpc_fixed [90 % CI]", "adaptive's improvement over it [90 % CI]"],
            [[m, ATTRIBUTION.get(m, "the paper's method"), success[m], _interval(stats["aggregate_physical"][m]),
              _interval(imp.get(f"{m}_vs_nmpc_fixed"), " %"), _interval(imp.get(f"nmpc_adaptive_vs_{m}"), " %")]
             for m in stats["aggregate_physical"]])
    if summary.get("events"):
        s.text(f"Event-aligned view: the indicators within ±{summary['event_window_s']:g} s of each instruction "
               "(after t = 0) of the adaptive controller, against the fixed NMPC over the same stretch of x on the "
               "same seed; physical aggregate of the window's maxima, interval over instructions.")
        s.table(["terrain", "class", "instructions", "adaptive", "fixed", "improvement [90 % CI]"],
                [[t, c, e["instructions"], e["adaptive"], e["fixed"], _interval(e["improvement_physical_pct"], " %")]
                 for t, classes in summary["events"].items() for c, e in classes.items()])
    if summary.get("reference_gap"):
        _reference_gap(s, summary["reference_gap"])
    s.figures_present(src.directory, (("penalties_physical.png", "Penalties per terrain, physical normalisation, "
                                       "90 % paired-bootstrap intervals"),
                                      ("penalties_paper.png", "Penalties per terrain, paper normalisation (the "
                                       "paper's three methods)"),
                                      ("raw_indicators.png", "Raw indicators in SI units (means over repeats)")))
    per: dict = {}
    for row, (_, r) in enumerate(runs.iterrows(), start=1):
        per.setdefault(r["terrain"], {}).setdefault(r["method"], []).append(
            {"ledger_row": row, "repeat": int(r["repeat"]), "seed": int(r["seed"])})
    provenance = {"ledger": "runs.csv", "config_hash": src.config_hash, "directory": src.where, "runs": per}
    return s, {**summary, "provenance": provenance}


REFERENCE_GAP_ROWS = {"aggregate_physical": "aggregate (whole episode)", "stability_physical": "Stability",
                      "swing_physical": "Swing", "shock_physical": "Shock",
                      "approach_physical": "phase: approach (aggregate)",
                      "feature_physical": "phase: climb or descent (aggregate)",
                      "level_off_physical": "phase: level-off (aggregate)",
                      "tracking_front_rms": "front flipper tracking RMS (rad)",
                      "tracking_rear_rms": "rear flipper tracking RMS (rad)"}


def _reference_gap(s: Section, gap: dict) -> None:
    """Where the fixed NMPC loses to the geometric controller (``metrics.breakdown``), as a measured statement."""
    ref, ours, by = gap["reference"], gap["method"], gap["by_terrain"]
    s.text(f"Where {ours} loses to {ref}, whose flipper targets it tracks: {ref} minus {ours} per physical term, "
           "per phase of the course (approach until the front tip reaches the first edge, climb or descent until "
           "the COM passes the last edge, level-off to the goal; the physical aggregate of each phase's maxima) and "
           "in tracking the same rules' flipper targets, paired by repeat, 90 % bootstrap interval (negative: "
           f"{ref} lower).")

    terrains = list(by)
    s.table(["", *terrains, f"{ref} / {ours} (all)"],
            [[label, *[gap_cell(by[t][key]) for t in terrains],
              "–" if by["all"][key]["mean"] is None else f"{by['all'][key]['reference']:.3f} / "
                                                       f"{by['all'][key]['method']:.3f}"]
             for key, label in REFERENCE_GAP_ROWS.items()])
    everywhere = by["all"]
    terms = {t: everywhere[f"{t}_physical"]["mean"] for t in ("stability", "swing", "shock")}
    phases = {p: everywhere[f"{p}_physical"]["mean"] for p in gap["phases"] if everywhere[f"{p}_physical"]["mean"]
              is not None}
    worst_term, worst_phase = min(terms, key=terms.get), min(phases, key=phases.get)
    front = everywhere["tracking_front_rms"]
    s.text(f"Measured over {everywhere['aggregate_physical']['pairs']} pairs: the largest term gap is "
           f"{worst_term.capitalize()} (" + ", ".join(f"{t.capitalize()} {v:+.3f}" for t, v in terms.items())
           + f"; the aggregate, their mean, {everywhere['aggregate_physical']['mean']:+.3f}), the largest phase "
           f"gap is {worst_phase.replace('_', '-')} ({phases[worst_phase]:+.3f}), and {ours} "
           f"tracks the same front-flipper targets with an RMS error of {front['method']:.3f} rad against "
           f"{ref}'s {front['reference']:.3f}.")


TUNING_COMMAND = ("python -m pipeline +experiment=tuning_reference hydra/launcher=local_parallel; python -m pipeline "
                  "+experiment=nmpc_tuning hydra/launcher=local_parallel model.flippers=learned,kinematic "
                  "controller.params.v_max=0.3,0.35")


def tuning(path: Path) -> Section:
    """The tuning behind the fixed NMPC's configuration (``+experiment=nmpc_tuning``, committed JSON)."""
    s = Section("The fixed NMPC's configuration, chosen on tuning seeds")
    if not path.is_file():
        return _missing(s, TUNING_COMMAND)
    ranking = json.loads(path.read_text())
    s.text("The fixed NMPC (and the adaptive NMPC's start) run with `controller.v0` = 0.30 m/s, λ_0's v_max = "
           "0.35 m/s and `model.flippers=kinematic`, chosen against the geometric controller on repeats 200–209 of "
           "the three terrains, seeds no other number here uses (`" + TUNING_COMMAND + "`). Geometric minus "
           "configuration, physical aggregate, 90 % paired-bootstrap intervals; ≥ 0: not worse. Read success and "
           "time to goal with it: a timed-out episode's maxima stay small, and the max-based aggregate rewards "
           "driving slowly.")
    terrains = sorted({t for r in ranking for t in r["by_terrain"]})
    s.table(["configuration", "pairs", "all", *terrains, "success", "time to goal (s)", "geometric's (s)"],
            [[f"`{r['configuration']}`", r["aggregate"]["pairs"], gap_cell(r["aggregate"]),
              *(gap_cell(r["by_terrain"][t]) if t in r["by_terrain"] else "–" for t in terrains),
              f"{r['success_rate']['method']:.2f}", fmt(r["time_to_goal_s"]["method"]),
              fmt(r["time_to_goal_s"]["reference"])] for r in ranking])
    return s


def sensitivity(directory: Path) -> Section:
    """The one-at-a-time sensitivity behind the rule table (``make sensitivity``, committed JSON)."""
    s = Section("Sensitivity of the rule table's edits (the evidence behind conf/llm/rules.yaml)")
    found = sorted(directory.glob("*.json")) if directory.is_dir() else []
    if not found:
        return _missing(s, "make sensitivity")
    s.text("Each class's edits, one at a time (a flipper pair together), applied from the start to the fixed NMPC "
           "on the class's terrain, against λ_0 on the same seeds — repeats 100–109, apart from the comparison's "
           "0–9, so no rule is chosen on the seeds it is judged on. Positive improvement: the edit lowers the "
           "physical aggregate; a failed run's maxima stop where it stalled, so read success first.")
    for path in found:
        r = json.loads(path.read_text())
        s.text(f"**{r['class']}** on {r['terrain']} ({len(r['repeats'])} paired repeats, {r['interval']}):")
        s.table(["probe", "success", "aggregate (physical) [90 % CI]", "improvement vs λ_0 [90 % CI]",
                 "time to goal (s)"],
                [[probe, p["success_rate"], _interval(p["aggregate_physical"]),
                  _interval(p["improvement_physical_pct"], " %"),
                  p["time_to_goal_s"] if p["time_to_goal_s"] is not None else "–"] for probe, p in r["probes"].items()])
    return s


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


def sweep(found: list[Source], compare_src: Source | None, numbers: list[int], regulator: str) -> Section:
    """``numbers``: the ledger rows of the terrains' best trials, in ``best_trials``' order."""
    s = Section("λ sweeps: the black-box upper bound for adaptation (grid and Optuna)")
    if not found:
        return _missing(s, "python -m pipeline +experiment=sweep_optuna terrain=stairs_down")
    import pandas as pd

    s.text("Each sweep holds one λ per run (the fixed NMPC) and minimises `sweep_objective` = the run's physical "
           "penalty + `compare.failure_cost` if it fails. Beside the best λ: the language-guided controller's and "
           "the paper-default fixed NMPC's mean objective on the same terrain (from the comparison; the language-"
           f"guided controller is guided by {regulator}). Each best trial is a ledger row.")
    runs = pd.read_csv(compare_src.directory / "runs.csv") if compare_src else pd.DataFrame()
    rows = []
    for src, group, best in best_trials(found):
        terrain = best.terrain
        lam = ", ".join(f"{k.removeprefix('controller.params.')}={float(v):.3g}"
                        for k, v in override_values(split_overrides(best.overrides)).items()
                        if k.startswith("controller.params."))
        kind = "optuna" if (src.directory / "optimization_results.yaml").exists() else "grid"

        def mean_of(method: str, terrain=terrain) -> float | None:
            sel = runs[(runs.method == method) & (runs.terrain == terrain)] if len(runs) else runs
            return float(sel.sweep_objective.mean()) if len(sel) and "sweep_objective" in sel else None

        rows.append([terrain, kind, len(group), float(best.sweep_objective), lam, mean_of("nmpc_adaptive"),
                     mean_of("nmpc_fixed"), f"{numbers[len(rows)]} / `{src.config_hash}`"])
    s.table(["terrain", "search", "runs", "best objective", "best λ", "adaptive (language)", "fixed (paper λ)",
             "ledger row / config hash"], rows)
    return s


def generalization(src: Source | None, paper: PaperClaims, row: int, regulator: str, trained: dict) -> Section:
    """``row``: its ledger row; ``trained``: the training data's step-height ranges by terrain (m)."""
    s = Section("Generalisation: one course, several heights (Sec. V-E, Fig. 7)")
    if src is None:
        return _missing(s, "python -m pipeline stage=generalize")
    rows = json.loads((src.directory / "per_height.json").read_text())
    m = read_metrics(src.directory)
    guided = f" (guided by {regulator})" if m.get("controller") == "nmpc_adaptive" else ""
    ranges = "; ".join(f"{t} {lo:.2f}–{hi:.2f} m" for t, (lo, hi) in trained.items())

    def inside(h: float) -> bool:
        return any(lo - 1e-9 <= h <= hi + 1e-9 for lo, hi in trained.values())

    passed = sum(bool(r["passed"]) for r in rows)
    unseen = [r for r in rows if not inside(r["height_m"])]
    s.text(f"Source: {src.line(str(row))}. Controller `{m.get('controller')}`{guided}, success {m.get('success')}, "
           f"{passed} of {len(rows)} heights passed. Paper: {paper.generalize}. Step heights in the training data: "
           f"{ranges}.")
    s.text(("Paper claim: **reproduced** — every height passed" if passed == len(rows) else
            f"Paper claim: **not reproduced** — {len(rows) - passed} of {len(rows)} heights not passed")
           + (f"; {len(unseen)} of the heights lie outside the training range." if unseen else
              "; but every tested height lies inside the training range, so this tests interpolation, not "
              "generalisation to unseen heights."))
    s.table(["height (m)", "in training range", "passed", "Stability", "Swing", "Shock", "aggregate",
             "max |pitch| (rad)", "max |a_z| (m/s²)"],
            [[r["height_m"], "inside" if inside(r["height_m"]) else "outside", r["passed"], r["stability_physical"],
              r["swing_physical"], r["shock_physical"], r["aggregate_physical"], r["max_abs_pitch"], r["max_abs_az"]]
             for r in rows])
    s.figure(src.directory / "generalize.png", "Trajectory, flipper angles, pitch and λ per height (Fig. 7)")
    return s


def _ci(r: dict, j: int = -1) -> str:
    return f"{r['mean'][j]:.4g} [{r['ci90'][j][0]:.4g}, {r['ci90'][j][1]:.4g}]"


def loss_search_lines(path: Path, used: dict) -> list[str]:
    """What the committed loss-weight search (``report.loss_search``, the search multirun's summary.csv)
    chose, and whether the ablation's weights are those."""
    if not path.exists():
        return [f"No loss-weight search record at `{path.name}`: the weights are the config's, not chosen on "
                "validation (`python -m pipeline +experiment=loss_search`)."]
    import pandas as pd

    trials = pd.read_csv(path)

    def weights(trial: Any) -> dict[str, float]:
        return {k.removeprefix("model.loss."): float(v)
                for k, v in override_values(split_overrides(trial.overrides)).items() if k.startswith("model.loss.")}

    def is_used(trial: Any) -> bool:
        return all(abs(float(used[k]) - v) <= 1e-3 * abs(v) for k, v in weights(trial).items())

    best = trials.loc[trials.val_score.idxmin()]
    lines = [f"Loss weights chosen on the validation episodes by `+experiment=loss_search` ({len(trials)} Optuna "
             f"trials, each a Type-3 model scored by its step-10 open-loop error relative to the motion, "
             f"`val_score`; best {float(best.val_score):.5g} (trial {best.job}), worst "
             f"{float(trials.val_score.max()):.4g}): " + ", ".join(f"{k} = {v:.3g}" for k, v in weights(best).items())
             + "."]
    if is_used(best):
        lines.append("The ablation trained with these weights (`conf/model/residual_mlp.yaml`).")
    else:
        match = [t for _, t in trials.iterrows() if is_used(t)]
        lines.append("**The ablation's weights are not the search's best**: " + ", ".join(
            f"{k} = {float(used[k]):.3g}" for k in weights(best)) + (
            f" are trial {match[0].job}'s (val_score {float(match[0].val_score):.5g}, "
            f"{float(match[0].val_score) - float(best.val_score):+.2g} from the best)." if match else
            ", which no trial of the search had: the config does not record the search."))
    return lines


def ablation(src: Source | None, paper: PaperClaims, loss_search: Path) -> tuple[Section, dict]:
    """The section and ``ablation.json`` (the stage's, copied into the report)."""
    s = Section("Neural kinematics: loss ablation (Sec. V-C, Table I, Figs. 4–5)")
    if src is None or not (src.directory / "ablation.json").exists():
        return _missing(s, "python -m pipeline stage=ablation"), {}
    a = json.loads((src.directory / "ablation.json").read_text())
    sp, h = a["splits"], a["horizon"]
    s.text(f"Source: {src.line()}. Three splits by episode: train {sp['train']['episodes']} episodes "
           f"({sp['train']['samples']} samples), validation {sp['validation']['episodes']} "
           f"({sp['validation']['samples']}; early stopping and the loss weights), test {sp['test']['episodes']} "
           f"({sp['test']['samples']}, generated apart with seed {sp['test']['seed']}; scored once). RMSE at step "
           f"{h} of open-loop windows: mean over {len(a['seeds'])} seeds with a {a['interval']}; "
           f"{a['test_windows']} test windows. Paper: {paper.ablation}.")
    for line in loss_search_lines(loss_search, a["loss_weights"]):
        s.text(line)
    rmse, versus = a["rmse"], a["step_h_vs_type3"]
    main = [v for v in a["variants"] if v.isdigit()]
    best = {c: min(main, key=lambda v, c=c: rmse[v][c]["mean"][-1]) for c in STATE_NAMES}
    clear = [c for c in STATE_NAMES if all(versus[v][c]["ci90"][0] > 0 for v in main if v != "3")]
    wins = [c for c, v in best.items() if v == "3"]
    s.text(("Paper claim: **reproduced** — Type 3 has the lowest step-10 RMSE for every component"
            if len(wins) == len(best) else
            f"Paper claim: **not reproduced** — Type 3 has the lowest step-10 RMSE for {len(wins)} of {len(best)} "
            "components (" + ", ".join(f"{c}: Type {v}" for c, v in best.items()) + ")")
           + f"; its advantage over both other types is outside the 90 % paired interval for {len(clear)} of "
             f"{len(best)} components" + (f" ({', '.join(clear)})." if clear else "."))
    s.table(["component", *map(variant_name, a["variants"]), "commanded kinematics",
             "lowest (Types 1–3)"],
            [[c, *[_ci(rmse[v][c]) for v in a["variants"]], f"{rmse['kinematic'][c]['mean'][-1]:.4g}",
              f"Type {best[c]}"] for c in STATE_NAMES])
    kinematic = {c: rmse["kinematic"][c]["mean"][-1] for c in ("front_flipper", "rear_flipper")}
    s.text(f"The flippers against their commanded kinematics (step-{h} RMSE as a multiple of integrating the "
           "commanded rate; the target for the model the NMPC plans with is at most 1.5×): " + "; ".join(
               f"{variant_name(v)} " + " / ".join(f"{rmse[v][c]['mean'][-1] / kinematic[c]:.2f}×" for c in kinematic)
               for v in a["variants"] if v.isdigit() or "+" in v) + " (front / rear).")
    s.text(f"What each term costs: the step-{h} RMSE of each variant minus Type 3's, paired over the same test "
           "windows (negative: better than the full loss), 90 % interval.")
    s.table(["component", *[f"({variant_name(v)}) − Type 3" for v in versus if v != "kinematic"]],
            [[c, *[f"{versus[v][c]['mean']:+.3g} [{versus[v][c]['ci90'][0]:+.3g}, {versus[v][c]['ci90'][1]:+.3g}]"
                   for v in versus if v != "kinematic"]] for c in STATE_NAMES])
    s.figures_present(src.directory, (("rmse_per_step.png", "Per-step test RMSE by loss type, 90 % interval "
                                                            "(Fig. 5)"),
                                      ("trajectories_3x3.png", "Predicted vs. ground truth, three test windows per "
                                                               "type (Fig. 4)")))
    return s, a


def ppo(src: Source | None, terrains: int, held_out: dict[str, dict[str, float]], paper: PaperClaims) -> Section:
    """``terrains``: how many training terrains; ``held_out``: the geometry the report's config holds out,
    {terrain: {dimension: m}}, stated beside the results."""
    s = Section("PPO baseline (stable-baselines3, FTR-Bench's task): budget, learning curve, chance, held-out "
                "geometry")
    if src is None or not (src.directory / "evaluation.json").exists():
        return _missing(s, "python -m pipeline stage=train_ppo")
    m = read_metrics(src.directory)
    ev = json.loads((src.directory / "evaluation.json").read_text())["summary"]
    ftr = paper.ftr_bench
    s.text(f"Source: {src.line()}. Reward and termination are FTR-Bench's crossing task (stall, chassis height, "
           "pitch beyond 30° (45° on stairs up), roll, angular rates, +100 at the goal, −50 on roll-over; no reward "
           "for progress at the fixed 0.30 m/s). The training budget is far below FTR-Bench's: read the comparison's "
           "PPO rows with it.")
    s.table(["", "environment steps", "network", "simulator"],
            [["here", m.get("timesteps"), m.get("net_arch"), f"PyBullet, {m.get('wall_train_s', 0) / 60:.0f} min on "
              "one CPU core"], ["FTR-Bench", ftr.steps, ftr.network, ftr.simulator],
             ["`ppo=ftr` (opt-in)", "1 000 000", "512x512x512", "docs/experiments.md: measured rate and wall time"]])
    n = next(iter(ev["training"].values()))["episodes"]
    per_terrain = n // terrains
    held = "; ".join(f"{t} " + ", ".join(f"{k} {v:.2f} m" for k, v in g.items()) for t, g in held_out.items())
    s.text(f"Evaluation: the trained policy (deterministic), a uniform random policy and the geometric controller "
           f"(its flipper rates, the env's speed) on the same env seeds: {per_terrain} per terrain, {n} per policy "
           f"and geometry set; held-out geometry, outside every training draw: {held}.")
    rows = []
    for geometry, by_policy in ev.items():
        for policy, r in by_policy.items():
            rows.append([geometry.replace("_", "-"), policy, f"{r['return_mean']:.1f} ± {r['return_std']:.1f}",
                         r["success_rate"], r["tipped_rate"], r["episodes"]])
    s.table(["geometry", "policy", "return (mean ± std)", "success", "tipped", "episodes"], rows)
    gaps = {g: ev[g]["ppo"]["return_mean"] - ev[g]["random"]["return_mean"] for g in ev}
    s.text(f"PPO's mean return minus the random policy's: {gaps['training']:+.1f} on the training geometry, "
           f"{gaps['held_out']:+.1f} on the held-out geometry (the geometric controller's own means: "
           f"{ev['training']['geometric']['return_mean']:.1f} / {ev['held_out']['geometric']['return_mean']:.1f}); "
           f"from {n} episodes each, without an interval.")
    s.figures_present(src.directory, (("learning_curve.png", "PPO learning curve: return and success against steps, "
                                                             "with the random policy's and the geometric controller's "
                                                             "evaluation levels"),))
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




def _quote(s: Section, update: Update, record: dict) -> None:
    """One prompt → answer → gate outcome, in full."""
    gate = {"edits": update.edits, "dropped": update.dropped, **update.gate,
            "changed (before, after)": {k: [update.before[k], v] for k, v in update.changed.items()}}
    usage = record["response"]["usage"]
    s.text(f"Prompt (key `{record['key'][:16]}…`, template `{record['request']['template_version']}`, "
           f"{usage.get('prompt_tokens', '?')} prompt tokens):")
    s.code("\n\n".join(f"[{m['role']}]\n{m['content']}" for m in record["request"]["messages"]))
    s.text(f"Answer ({usage.get('completion_tokens', '?')} tokens, {record['meta']['latency_s']:.1f} s, finish "
           f"reason `{record['response']['finish_reason']}`):")
    s.code(record["response"]["text"])
    s.text("Gate outcome:")
    s.code(json.dumps(gate, indent=1))


def regulators(compare_src: Source | None, found: dict[str, Source | None], course: dict[str, Source | None],
               compare: dict, seed: int, numbers: dict[str, str], records: Path, bench: Path) -> Section:
    """The adaptive NMPC under each regulator on the comparison's paired seeds: ``found`` maps a regulator
    (an ``llm`` group) to its ``+experiment=regulators`` multirun (the rule table's episodes are the
    comparison's); ``course``: the generalisation course per regulator; ``numbers``: each regulator's ledger
    rows; ``records``: the committed cache records; ``bench``: ``stage=bench bench=llm``'s
    metrics.json, committed."""
    s = Section("Regulators side by side")
    if compare_src is None or not any(found.values()):
        return _missing(s, "python -m pipeline +experiment=regulators llm.cache.mode=record (make local-llm first)")
    runs = regulator_runs(compare_src, found)
    names = [name for name, src in found.items() if src is not None]
    _regulator_comparison(s, runs, {n: numbers[n] for n in names}, compare, seed)
    _regulator_courses(s, course)
    bench_doc = json.loads(bench.read_text()) if bench.exists() else None
    if bench_doc is not None:
        _llm_bench(s, bench_doc)
    for name in names:
        _recorded_answers(s, name, list(runs[runs.method == name].job_dir), records, bench_doc)
    return s


def regulator_runs(compare_src: Source, found: dict[str, Source | None]) -> Any:
    """One row per episode: the comparison's fixed and freeze-only rows, its adaptive rows as ``rules``, then
    each found regulator's multirun (``method`` = the regulator's name)."""
    import pandas as pd

    from pipeline.metrics.comparison import runs_of

    base = pd.read_csv(compare_src.directory / "runs.csv")
    runs = [base[base.method.isin(["nmpc_fixed", "nmpc_freeze_only"])],
            base[base.method == "nmpc_adaptive"].assign(method="rules")]
    runs += [runs_of(src.directory).assign(method=name) for name, src in found.items() if src is not None]
    return pd.concat(runs, ignore_index=True)


def _regulator_comparison(s: Section, runs: Any, rows_of: dict[str, str], compare: dict, seed: int) -> None:
    """Per terrain and regulator: the physical aggregate with its interval, success and the answer counts;
    then each language model against the rule table, the fixed NMPC and freeze-only, said plainly."""
    import pandas as pd

    from pipeline.metrics.comparison import regulator_statistics

    scales = {k: float(v) for k, v in compare["scales"].items()}
    cells, block = regulator_statistics(runs, scales, int(compare["bootstrap"]["resamples"]), seed)
    model = {name: str(r.llm_model) for name, r in runs.groupby("method").first().iterrows() if "llm_model" in r}
    s.text("The same adaptive NMPC, instructions and gate, with a different regulator answering eq. 15b: `rules`, "
           f"the deterministic rule table (`{model.get('rules', '?')}`, not a language model), and "
           + ", ".join(f"`{n}`, the language model `{model.get(n, '?')}` (ledger rows {rows_of[n]})"
                       for n in rows_of)
           + f". Every terrain × the comparison's {block['repeats_per_cell']} paired repeats; for reference the "
           "fixed NMPC (paper λ) and the freeze-only row (the same instructions and freezes, λ never edited). "
           "Physical aggregate, lower is better, 90 % paired-bootstrap intervals. "
           "*valid*: an answer holding one JSON object of numbers whose keys are all in S (at least one), each "
           "inside its bounds, or in the choices task (`llm.task=choices`) one word for every group; "
           "*applied*: the gate changed λ; *rejected*: the gate refused the whole update; *dropped*: keys or "
           "values the extraction removed.")
    asked = runs[~runs.method.isin(["nmpc_fixed", "nmpc_freeze_only"])]  # the rows with a regulator
    counts_of = {j: answer_counts(read_updates(Path(j))) for j in asked.job_dir}
    table = []
    for terrain in dict.fromkeys(runs.terrain):
        for method in dict.fromkeys(runs.method):
            sel = runs[(runs.terrain == terrain) & (runs.method == method)]
            counts = pd.DataFrame([counts_of[j] for j in sel.job_dir]).sum() if method in set(asked.method) else None
            lo, hi = cells.get(terrain, {}).get(method, {}).get("aggregate_physical", [float("nan")] * 2)
            agg = np.mean([physical_terms(r, scales)["aggregate_physical"] for r in sel.to_dict("records")])
            table.append([terrain, method, f"{agg:.3f} [{lo:.3f}, {hi:.3f}]", float(sel.success.mean()),
                          *([int(counts[k]) for k in ("asked", "valid", "applied", "rejected", "dropped", "errors")]
                            if counts is not None else ["–"] * 6)])
    s.table(["terrain", "regulator", "aggregate (physical) [90 % CI]", "success", "asked", "valid", "applied",
             "rejected", "dropped", "errors"], table)
    imp = block["improvement_physical_pct"]
    for name in rows_of:
        got = imp.get(f"{name}_vs_rules")
        s.text(f"`{name}` against the rule table: the physical aggregate is {_interval(got, ' %')} lower "
               f"({got['n_pairs']} pairs; positive: {name} better); against the fixed NMPC "
               f"{_interval(imp.get(f'{name}_vs_nmpc_fixed'), ' %')}; against freeze-only "
               f"{_interval(imp.get(f'{name}_vs_nmpc_freeze_only'), ' %')}.")
        counts = pd.DataFrame([counts_of[j] for j in runs[runs.method == name].job_dir]).sum()
        asked, valid, applied = (int(counts[k]) for k in ("asked", "valid", "applied"))
        verdicts = [f"all of its answers are valid ({valid} of {asked})" if valid == asked else
                    f"most of its answers are not valid ({valid} of {asked})" if valid < asked / 2 else
                    f"{valid} of its {asked} answers are valid",
                    f"most of its answers change nothing ({applied} of {asked} applied)" if applied < asked / 2
                    else f"{applied} of them changed λ"]
        reached, rules = runs[runs.method == name].success, runs[runs.method == "rules"].success
        if reached.sum() < rules.sum():
            verdicts.append(f"it reaches the goal in {int(reached.sum())} of {len(reached)} episodes, the rule "
                            f"table in {int(rules.sum())} of {len(rules)}")
        verdicts.append("its edits do not measurably help against the rule table (the interval includes 0 or lies "
                        "below it)" if got["ci90"][0] <= 0 else "it does measurably better than the rule table")
        s.text(f"**Said plainly**: with `{name}`, " + "; ".join(verdicts) + ".")


def _regulator_courses(s: Section, course: dict[str, Source | None]) -> None:
    """The generalisation course under each regulator: heights passed, the mean aggregate, the answer counts."""
    course_rows = []
    for name, src in course.items():
        if src is not None:
            heights = json.loads((src.directory / "per_height.json").read_text())
            scored = [h["aggregate_physical"] for h in heights if h["aggregate_physical"] is not None]
            c = answer_counts(read_updates(src.directory))
            course_rows.append([name, f"{sum(bool(h['passed']) for h in heights)} of {len(heights)}",
                                f"{np.mean(scored):.3f} ({len(scored)} heights)" if scored else "–", c["asked"],
                                c["valid"], c["applied"], c["rejected"], c["dropped"]])
    if course_rows:
        s.text("The generalisation course (Sec. V-E) under each regulator: one episode each.")
        s.table(["regulator", "heights passed", "mean aggregate over heights (physical)", "asked", "valid",
                 "applied", "rejected", "dropped"], course_rows)


def _llm_bench(s: Section, b: dict) -> None:
    """``stage=bench bench=llm``'s table: each template with and without the schema, on real prompts."""
    s.text(f"`stage=bench bench=llm` ({b['runtime.runtime']}, {b['runtime.server.n_threads']} threads, alone on "
           f"this machine): {b['contexts']} real prompts (the committed rule-table records' contexts) in each "
           "template, with and without the editable set's JSON Schema. *keys in S*: one JSON object of numbers, "
           "every key in S; *valid*: that, each value inside its bounds; *changes λ*: some value differs from "
           "λ_{t−1}. The recorded configuration is "
           f"`{b['recorded_configuration']}`.")
    s.table(["template", "schema", "keys in S", "valid", "changes λ", "prompt tokens", "generated tokens",
             "latency (s)", "prefill (tokens/s)", "decode (tokens/s)"],
            [[t, sch, b.get(f"{t}.{sch}.in_set_rate", "–"), b[f"{t}.{sch}.valid_rate"],
              b[f"{t}.{sch}.changes_rate"], int(b[f"{t}.{sch}.prompt_tokens_median"]),
              int(b[f"{t}.{sch}.completion_tokens_median"]), b[f"{t}.{sch}.latency_s_median"],
              b[f"{t}.{sch}.prefill_tok_s_median"], b[f"{t}.{sch}.decode_tok_s_median"]]
             for t in ("full", "compact") for sch in ("free", "schema") if f"{t}.{sch}.valid_rate" in b])


def _recorded_answers(s: Section, name: str, jobs: list[str], records: Path, bench: dict | None) -> None:
    """A regulator's recorded answers (latency, tokens, what answered them), and one pass quoted in full."""
    keys = [k for j in jobs for k in llm_keys(Path(j))]
    recs = [json.loads((records / f"{k}.json").read_text()) for k in dict.fromkeys(keys)
            if (records / f"{k}.json").exists()]
    if not recs:
        return
    lat = np.array([r["meta"]["latency_s"] for r in recs])
    tokens = [r["response"]["usage"] for r in recs]
    runtime = recs[0]["meta"].get("runtime", {})
    hit = bench["cache_hit_ms"] if bench is not None else None
    weights = (f"model file `{runtime['model_file']}`, SHA-256 `{runtime.get('model_sha256', '?')[:16]}…`"
               if "model_file" in runtime else f"weights SHA-256 `{runtime.get('weights_sha256', '?')[:16]}…`")
    s.text(f"`{name}`'s {len(recs)} recorded answers ({runtime.get('runtime', '?')}, {weights}): latency "
           f"median {np.median(lat):.1f} s (range {lat.min():.1f}–{lat.max():.1f} s), median "
           f"{np.median([t.get('prompt_tokens', 0) for t in tokens]):.0f} prompt and "
           f"{np.median([t.get('completion_tokens', 0) for t in tokens]):.0f} generated tokens; a cache hit "
           + (f"takes {hit:.3g} ms (`stage=bench bench=llm`), {1e3 * np.median(lat) / hit:,.0f}× faster."
              if hit else "is timed by `stage=bench bench=llm` (not run)."))
    by_key = {r["key"]: r for r in recs}
    passes = [u for j in jobs for u in read_updates(Path(j)) if u.key in by_key]
    changed = [u for u in passes if u.changed]
    quoted = next(((u, by_key[u.key]) for u in changed or passes), None)  # one that changed λ, if any
    if quoted:
        s.text(f"One of `{name}`'s passes, quoted in full (terrain class `{quoted[0].terrain['class']}`, "
               f"t = {quoted[0].t:.1f} s):")
        _quote(s, *quoted)


def _decoding(a: dict) -> str:
    """How an answerer's answer was made: rules, generation, or scoring (calibrated against what)."""
    if a["provider"] == "rules":
        return "rules"
    return a["decode"] if a["calibrate"] is None else f"{a['decode']}, calibrated on “{a['calibrate']}”"


def llm_eval(path: Path) -> Section:
    """The choices task on the labelled set (``bench=llm_eval``'s ``llm_eval.json``, committed): per answerer
    the valid rate, accuracy with the instruction, under a shuffled and a content-free one, how often the
    answer follows the instruction, and the accuracy per kind of item beside answering "default" everywhere."""
    s = Section("The language model on a labelled set")
    if not path.exists():
        return _missing(s, "make llm-eval")
    doc = json.loads(path.read_text())
    answerers, baseline = doc["answerers"], doc["always_default"]
    s.text(f"{doc['items']} labelled instructions (`{doc['set']}`), each answered in the choices format "
           f"(`llm.task=choices`) with its own instruction, another item's (shuffled) and a content-free one; "
           f"accuracy over the {baseline['labelled_cells']} labelled groups, an invalid answer counting as wrong. "
           f"Answering \"default\" everywhere scores {fmt(baseline['accuracy'])}. Replayed from `cache/llm_eval/`.")
    s.table(["answerer", "decoding", "shots", "valid", "accuracy", "shuffled", "content-free", "answer changes "
             "with the instruction", "distinct answers", "latency (s, median)", "prompt tokens (median)"],
            [[name, _decoding(a), a["shots"], a["valid_rate"], a["accuracy"], a["shuffled_accuracy"],
              a["content_free_accuracy"], a["changes_with_instruction"], a["distinct_answers"], a["latency_s_median"],
              a["prompt_tokens_median"]] for name, a in answerers.items()])
    s.text("Scoring (`llm.decode=score`) reads the model's log-likelihood of each option with the other groups at "
           "default; calibrated, it picks the option the instruction makes likelier than the content-free input "
           "does, so the content-free control answers \"default\" everywhere by construction.")
    if (best := doc.get("best")) is not None:
        t = doc["targets"]
        verdict = ("It clears the bar." if best["meets"] else
                   f"It falls short: {fmt(best['short_of_accuracy'])} below the accuracy target and "
                   f"{fmt(best['short_of_gap'])} short of the gap.")
        s.text(f"The bar for a language model (valid ≥ {t['valid_rate']}, accuracy ≥ {t['accuracy']}, its "
               f"shuffled-instruction accuracy at least {t['shuffled_gap']} lower): the best setting is "
               f"**{best['answerer']}**, accuracy {fmt(best['accuracy'])}, shuffled gap {fmt(best['shuffled_gap'])}. "
               f"{verdict} Against the rule table it does better on "
               f"{', '.join(best['beats_rules_on']) or 'no kind of item'} and worse on "
               f"{', '.join(best['behind_rules_on']) or 'none'}.")
    kinds = list(baseline["accuracy_per_kind"])
    s.table(["kind of item", "always default", *answerers],
            [[k, baseline["accuracy_per_kind"][k], *(a["accuracy_per_kind"][k] for a in answerers.values())]
             for k in kinds])
    return s


def preferences(path: Path) -> Section:
    """Who follows the operator's words in the closed loop (``make preferences``' ``preferences.json``,
    committed): per answerer the paired contrasts between the two preferences, and whether both the time
    to goal and the shock moved as asked with their intervals excluding zero."""
    s = Section("An operator preference in the closed loop")
    if not path.exists():
        return _missing(s, "make preferences")
    doc = json.loads(path.read_text())
    faster, gentler = doc["contrast"]
    s.text(f"The adaptive NMPC with every class instruction followed by “{doc['preferences'][faster]}” "
           f"({faster}) or “{doc['preferences'][gentler]}” ({gentler}), on the comparison's terrains and paired "
           f"repeats. Time to goal is {faster} − {gentler}, shock and aggregate {gentler} − {faster}: negative "
           f"where the words were followed. {doc['interval']}. An answerer follows the instruction when both "
           f"the time and the shock intervals lie below zero.")

    def cell(c: dict) -> str:
        return "–" if c["mean"] is None else f"{c['mean']:+.3g} [{c['ci90'][0]:+.3g}, {c['ci90'][1]:+.3g}] (n={c['n']})"

    s.table(["answerer", "pairs", f"reached the goal ({faster} / {gentler})", "time to goal (s)", "shock (physical)",
             "physical aggregate", "follows"],
            [[name, a["pairs"], f"{a['reached_goal'][faster]} / {a['reached_goal'][gentler]}",
              cell(a["time_to_goal_s"]), cell(a["shock_physical"]), cell(a["aggregate_physical"]), a["follows"]]
             for name, a in doc["answerers"].items()])
    return s
