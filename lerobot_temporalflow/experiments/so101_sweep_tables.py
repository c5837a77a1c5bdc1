"""The SO-101 sweep experiment's rows and the tables of their results (``so101_sweep_experiment.py --table``).

``ROWS`` (each row's history mode, flow-loss weight and memory, in training order) lives here because every table is
ordered by it; the runner (so101_sweep_runner) trains from it and imports this module, never the reverse. A result is
a row-seed's ``done.json`` (or its copy under ``--results``): the held-out measure (so101_sweep_heldout.measure),
the diagnostic and the closed-loop eval. The tables read them: the primary frames' loss against the exact
single-frame bound, paired frame by frame with Student t intervals across the held-out episodes and across seeds
(statistics), the distractor's correlated/anticorrelated pairs, the closed-loop precision, the earlier checkpoints,
the budget curves and the eval-time settings.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from lerobot_temporalflow.experiments.statistics import (
    across_seeds, format_interval, per_episode_interval, wilson_interval)


# name -> (history_mode, flow_loss_weight or None, MEM (frames, stride) or None)
# In the order they train: the comparison the experiment is about (pi0.5, lambda = 1, lambda = 0) first, so a
# partial table already answers it.
ROWS = {
    "pi05": ("none", None, None),
    "queries_l1": ("queries", 1.0, None),
    "queries_l0": ("queries", 0.0, None),
    "multi_frame": ("multi_frame", None, None),
    "mem": ("mem", None, (3, 8)),
    "queries_l10": ("queries", 10.0, None),
    "pi05_ema": ("none", None, None),
    "queries_l1_ema": ("queries", 1.0, None),
}
# Rows trained with an exponential moving average of the weights (LeRobot's --ema.type: warmup, the Diffusion Policy
# reference's schedule) and measured with the averaged weights (pretrained_model_ema/); their live weights are the
# row without the suffix, bit for bit (the average changes no training step).
EMA_ROWS = ("pi05_ema", "queries_l1_ema")


# The distractor regime (--distractor): a result's measures on the held-out episodes with the spinner's motion flipped
# (the same episodes, seeds and draws per frame) are kept under this key.
ANTI = "anticorrelated"
AT_STEP = re.compile(r"_seed\d+_at(\d+)\.json$")  # a kept measure of an earlier checkpoint (offline_at)
ORACLE_RESULT = "single_frame_oracle.json"  # the single-frame closed-loop ceiling (so101_sweep_runner.oracle_stage)


# ------------------------------------------------------------------------------------------------ paired per frame
def primary_frames(per_frame: dict) -> np.ndarray:
    """The frames the experiment is judged on: ambiguous and scored (a result of the task before the pre-roll
    existed has no ``scored``: every frame counts as scored there)."""
    flags = np.asarray(per_frame["ambiguous"], bool)
    return flags & np.asarray(per_frame.get("scored", [True] * len(flags)), bool)


def bound_excess(heldout: dict) -> tuple[float, float] | None:
    """The flow-matching loss minus its single-frame bound on the primary frames, paired frame by frame, with a
    95 % t interval across the held-out episodes (frames of one episode are not independent). None for a result
    measured before the per-frame flags were kept."""
    per = heldout["per_frame"]
    if "ambiguous" not in per:
        return None
    diff = np.asarray(per["flow_matching_loss"]) - np.asarray(per["flow_matching_bound"])
    return primary_per_episode(diff, per)


def primary_per_episode(per_frame_values, per_frame: dict) -> tuple[float, float]:
    """A per-frame quantity averaged over each held-out episode's primary frames, then over the episodes, with a
    95 % t interval across them (frames of one episode are not independent)."""
    return per_episode_interval(per_frame_values, per_frame["episode"], primary_frames(per_frame))


# Row pairs the table compares frame by frame: the flow term's effect (lambda against 0, the same initialisation per
# seed, since lambda changes no parameter) and the queries, with and without the flow term, against raw history (the
# paper's ablation: multi-frame history, two queries without flow, with flow).
COMPARISONS = (("queries_l1", "pi05"), ("queries_l0", "pi05"), ("queries_l1", "queries_l0"),
               ("queries_l10", "queries_l0"), ("queries_l1", "multi_frame"), ("queries_l0", "multi_frame"),
               ("queries_l1_ema", "pi05_ema"), ("queries_l1_ema", "queries_l1"))


def paired_difference(results_a: list[dict], results_b: list[dict]) -> dict | None:
    """Row A's flow-matching loss minus row B's on the primary frames, frame by frame (every row is measured with
    the same noise and time per frame), for each seed both rows have. Per seed: the mean with a 95 % t interval across
    the held-out episodes; across seeds: the mean of the per-seed means with a 95 % t interval across seeds (the
    seed is the unit the question is about). None when the rows share no seed with per-frame flags."""
    by_seed = {r["seed"]: r for r in results_b}
    per_seed = {}
    for ra in sorted(results_a, key=lambda r: r["seed"]):
        rb = by_seed.get(ra["seed"])
        if rb is None or "ambiguous" not in ra["heldout"]["per_frame"] or \
                "ambiguous" not in rb["heldout"]["per_frame"]:
            continue
        pa, pb = ra["heldout"]["per_frame"], rb["heldout"]["per_frame"]
        if pa["episode"] != pb["episode"] or pa["ambiguous"] != pb["ambiguous"] or \
                pa.get("scored") != pb.get("scored"):
            raise ValueError(f"{ra['row']} seed {ra['seed']} and {rb['row']} seed {rb['seed']} were measured on "
                             "different held-out frames; pair only results of one held-out recording")
        diff = np.asarray(pa["flow_matching_loss"]) - np.asarray(pb["flow_matching_loss"])
        per_seed[ra["seed"]] = primary_per_episode(diff, pa)
    if not per_seed:
        return None
    return {"per_seed": per_seed, "across_seeds": across_seeds(per_seed)}  # 1 seed: None (no spread)


def comparison_table(done: list[dict]) -> str:
    lines = ["| A − B, FM loss on the primary frames | seeds | across seeds (95 %) | per seed (95 % across episodes) |",
             "|---|---|---|---|"]
    for a_row, b_row in COMPARISONS:
        d = paired_difference([r for r in done if r["row"] == a_row], [r for r in done if r["row"] == b_row])
        if d is None:
            continue
        across = "–" if d["across_seeds"] is None else f"{d['across_seeds'][0]:+.4f} ± {d['across_seeds'][1]:.4f}"
        per = " / ".join(f"{s}: {m:+.4f} ± {h:.4f}" for s, (m, h) in d["per_seed"].items())
        lines.append(f"| {a_row} − {b_row} | {len(d['per_seed'])} | {across} | {per} |")
    return "\n".join(lines) if len(lines) > 2 else ""


# ------------------------------------------------------------------------------------------------ table
def interval(values) -> str:
    return format_interval(values)


def pct(values) -> str:
    v = 100 * np.asarray(values, float)
    return format_interval(v, digits=1, signed=True) + (" %" if len(v) else "")


def primary_split(heldout: dict) -> dict:
    """The held-out split a result is judged on: ``primary`` (ambiguous and scored); a result of the task before
    the pre-roll has only ``ambiguous``."""
    return heldout["primary"] if "primary" in heldout else heldout["ambiguous"]


def table(root: Path, results: Path | None = None) -> str:
    paths = sorted((root / "runs").glob("*/seed*/done.json"))
    oracle = [p for p in (root / "data" / ORACLE_RESULT,) if p.is_file()]
    if results is not None and Path(results).is_dir():  # kept results of other machines / sessions
        paths += sorted(p for p in Path(results).glob("*_seed*.json")  # after the local ones: the kept record wins
                        if not p.name.endswith(("_curve.json", "_settings.json")) and not AT_STEP.search(p.name))
        oracle += [p for p in (Path(results) / ORACLE_RESULT,) if p.is_file()]
    found = {}  # (row, seed) -> (result, the file it came from)
    for p in paths:
        d = json.loads(p.read_text())
        found[(d["row"], d["seed"])] = (d, p)
    done = [d for d, _ in found.values()]
    if not done:
        return "no row-seed has finished yet"
    budgets = {}
    for d, p in found.values():
        budgets.setdefault((d["steps"], d["batch_size"], bool(d.get("init_from")), d.get("distractor", ""),
                            d.get("pan_end"), bool(d.get("hide_robot")), bool(d.get("robot_free_history"))),
                           []).append(p)
    if len(budgets) > 1:  # one table is one budget: rows trained for different steps are not comparable
        raise ValueError("these results were trained with different budgets; print one --out / --results pair at a "
                         "time: " + "; ".join(f"{s} steps x batch {b}{', fine-tuned' if f else ''}"
                                              f"{f', distractor {dis}' if dis else ''}"
                                              f"{f', pan_end {end}' if end is not None else ''}"
                                              f"{', robot hidden' if hidden else ''}"
                                              f"{', history from the robot-free view' if free else ''}: "
                                              f"{', '.join(str(p) for p in ps[:3])}{' …' if len(ps) > 3 else ''}"
                                              for (s, b, f, dis, end, hidden, free), ps in budgets.items()))
    h = done[0]["heldout"]
    prim, other = primary_split(h), h["other"]
    episodes = len(set(h["per_frame"]["episode"]))
    sampler = prim.get("sampler_error_bound")
    lines = [
        f"Held-out: {episodes} episodes, {prim['frames']} primary frames (ambiguous, full history for every twin) + "
        f"{other['frames']} other scored frames"
        + (f" + {h['pre_roll']['frames']} pre-roll frames" if "pre_roll" in h else "")
        + f", {h.get('noise_draws', 1)} noise/time draw(s) per frame, the same for every model."
        + (f" The small-motion sweep: amplitude ±{done[0]['pan_end']} rad (the default ±0.7)."
           if done[0].get("pan_end") is not None else "")
        + (" The robot is not drawn (the positive control: the distractor is the only motion in the image)."
           if done[0].get("hide_robot") else "")
        + (" The history rows read their history from the head camera without the robot (the positive control with "
           "the robot in view: the current frame shows the arm, the history only the distractor's motion)."
           if done[0].get("robot_free_history") else "")
        + (" Every row-seed fine-tuned from a trained single-frame checkpoint (--policy.init_from_pi05), "
           f"{len({d['init_from'] for d in done})} in all, e.g. {min(d['init_from'] for d in done)}."
           if done[0].get("init_from") else "")
        + " Single-frame bounds "
        f"on the primary frames (normalized action units): flow-matching loss {prim['flow_matching_bound']:.4f} (the "
        f"Bayes-optimal single-frame velocity at the same draws), squared chunk error {prim['mse_bound']:.4f} for "
        "the best point prediction"
        + (f", {sampler:.4f} for the perfect single-frame sampler (its Euler run from the same noise)"
           if sampler is not None else "") + "; on the other frames all are 0."]
    if oracle:
        o = json.loads(oracle[-1].read_text())
        lo, hi = wilson_interval(o["successes"], o["n"])
        lines[-1] += (f" Closed-loop ceiling of a single-frame policy (the Bayes single-frame sampler acting through "
                      f"LeRobot's eval loop): {o['successes']}/{o['n']} [{lo:.2f}, {hi:.2f}], "
                      f"{o['replans']['right_way']}/{o['replans']['replans']} replans the right way, ends reached at "
                      f"{o['replans'].get('reached', '–')}/{o['replans']['turns']} of the replans that turn.")
    lines += ["",
        "| row | seeds | FM loss, primary | per seed (below the bound) | minus the bound, per seed (95 % across "
        "episodes) | minus the bound, across seeds (95 %) | FM loss, other | FM loss, pre-roll | sampled chunk "
        "error, primary | removed | swapped | other episode | EPE t-8 / zero px | replans the right way, ends reached | "
        "success (Wilson 95 %) | train min |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in ROWS:
        rs = sorted((d for d in done if d["row"] == row), key=lambda r: r["seed"])
        if not rs:
            continue
        diag = lambda c: pct([r["diagnose"][c]["rel"] for r in rs if c in r["diagnose"]])  # noqa: E731
        epe = [r["flow_epe"] for r in rs if r["flow_epe"]]
        k, n = sum(r["eval"]["successes"] for r in rs), sum(r["eval"]["n"] for r in rs)
        lo, hi = wilson_interval(k, n)
        epe_s = (f"{np.mean([e[next(iter(e))]['model'] for e in epe]):.1f} / "
                 f"{np.mean([e[next(iter(e))]['zero'] for e in epe]):.1f}") if epe else "–"
        prim_fm = [primary_split(r["heldout"])["flow_matching_loss"] for r in rs]
        below = sum(v < prim["flow_matching_bound"] for v in prim_fm)
        excess = [bound_excess(r["heldout"]) for r in rs]
        excess_s = " / ".join("–" if e is None else f"{e[0]:+.4f} ± {e[1]:.4f}" for e in excess)
        means = [e[0] for e in excess if e is not None]
        across = format_interval(means, signed=True) if len(means) > 1 else "–"  # one seed: no spread to show
        pre = [r["heldout"]["pre_roll"]["flow_matching_loss"] for r in rs if "pre_roll" in r["heldout"]]
        replans = [r["eval"]["replans"] for r in rs if "replans" in r["eval"]]
        right = (f"{sum(p['right_way'] for p in replans)}/{sum(p['replans'] for p in replans)}, ends reached "
                 f"{sum(p.get('reached', 0) for p in replans)}/{sum(p['turns'] for p in replans)}" if replans else "–")
        lines.append(
            f"| {row} | {len(rs)} | {interval(prim_fm)} | "
            f"{' / '.join(f'{v:.4f}' for v in prim_fm)} ({below}/{len(rs)}) | {excess_s} | {across} | "
            f"{interval([r['heldout']['other']['flow_matching_loss'] for r in rs])} | {interval(pre) if pre else '–'} | "
            f"{interval([primary_split(r['heldout'])['sampled_error'] for r in rs])} | {diag('removed')} | "
            f"{diag('swapped')} | {diag('other_episode')} | {epe_s} | {right} | {k}/{n} [{lo:.2f}, {hi:.2f}] | "
            f"{np.mean([r['seconds']['train_s'] for r in rs]) / 60:.1f} |")
    lines += distractor_table(done)
    lines += precision_table(done, json.loads(oracle[-1].read_text()) if oracle else None)
    compared = comparison_table(done)
    if compared:
        lines += ["", "Paired by seed and frame (the same noise and time per frame in every row):", "", compared]
    lines += earlier_checkpoints_table(results)
    curves = sorted(Path(results).glob("*_seed*_curve.json")) if results is not None and Path(results).is_dir() else []
    if curves:
        loaded = {p.name[: -len("_curve.json")]: json.loads(p.read_text()) for p in curves}
        steps = sorted({c["step"] for curve in loaded.values() for c in curve})
        lines += ["", "Closed loop against the training budget (success, replans the right way and the chunks' roughness "
                  "per checkpoint):",
                  "", "| row-seed | " + " | ".join(str(s) for s in steps) + " |", "|---|" + "---|" * len(steps)]
        for name, curve in loaded.items():
            at = {c["step"]: c for c in curve}
            lines.append(f"| {name} | " + " | ".join(
                f"{at[s]['successes']}/{at[s]['n']} ({at[s]['replans']['right_way']}/{at[s]['replans']['replans']}"
                + (f", {at[s]['replans']['roughness_rad']:.2f} rad" if "roughness_rad" in at[s]['replans'] else "")
                + ")" if s in at else "–" for s in steps) + " |")
    settings = sorted(Path(results).glob("*_seed*_settings.json")) if results is not None and Path(results).is_dir() \
        else []
    if settings:
        trained = {(d["row"], d["seed"]): d["eval"] for d in done}
        lines += ["", "The final checkpoints under eval-time settings (`--eval-settings`: no retraining; the trained "
                      "setting is 10 denoising steps, a replan every 16 steps):", "",
                  "| row-seed | setting | success | replans the right way | RMSE at an end (rad) | roughness (rad) |",
                  "|---|---|---|---|---|---|"]
        for p in settings:
            name = p.name[: -len("_settings.json")]
            row, seed = name.rsplit("_seed", 1)
            runs = {"as trained": trained.get((row, int(seed))), **json.loads(p.read_text())}
            for setting, r in runs.items():
                if r is None or "roughness_rad" not in r.get("replans", {}):
                    continue
                rp = r["replans"]
                lines.append(f"| {name} | {setting} | {r['successes']}/{r['n']} | {rp['right_way']}/{rp['replans']} | "
                             f"{rp['at_end_rmse_rad']:.3f} | {rp['roughness_rad']:.3f} |")
    return "\n".join(lines)


def flip_change(result: dict) -> tuple[float, float] | None:
    """A row-seed's flow-matching loss on the anticorrelated held-out episodes minus on the correlated ones, paired
    frame by frame (the same episodes, frames and noise/time draws; only the spinner's motion differs), on the
    primary frames, with a 95 % t interval across the held-out episodes. None without the anticorrelated measure."""
    if ANTI not in result:
        return None
    pc, pa = result["heldout"]["per_frame"], result[ANTI]["heldout"]["per_frame"]
    if pc["episode"] != pa["episode"] or pc["ambiguous"] != pa["ambiguous"] or pc.get("scored") != pa.get("scored"):
        raise ValueError(f"{result['row']} seed {result['seed']}: the correlated and anticorrelated held-out "
                         "recordings hold different frames; they must be the same episodes")
    diff = np.asarray(pa["flow_matching_loss"]) - np.asarray(pc["flow_matching_loss"])
    return primary_per_episode(diff, pc)


def distractor_table(done: list[dict]) -> list[str]:
    """The distractor regime per row: each measure on the correlated held-out episodes (as trained) next to the
    anticorrelated ones (the spinner's motion flipped), and the paired change anticorrelated - correlated."""
    with_anti = [d for d in done if ANTI in d]
    if not with_anti:
        return []
    bound_c = primary_split(with_anti[0]["heldout"])["flow_matching_bound"]
    bound_a = primary_split(with_anti[0][ANTI]["heldout"])["flow_matching_bound"]
    shapes = sorted({d.get("distractor_shape", "spinner") for d in with_anti})  # results before the stripes: spinner
    if len(shapes) > 1:
        raise ValueError(f"one table of distractor results holds the shapes {shapes}: keep each in its own --results")
    mover = {"spinner": "the spinner in the head camera turns",
             "stripes": "the stripes behind the arm scroll"}[shapes[0]]
    lines = ["", f"Distractor: {mover} with the pan in training and in the correlated "
             "held-out episodes, against it in the anticorrelated ones (the same episodes, seeds and draws per "
             f"frame; the labels robot-only). Single-frame bound on the primary frames: {bound_c:.4f} correlated, "
             f"{bound_a:.4f} anticorrelated (one frame shows the same in both). Each cell: correlated → "
             "anticorrelated.", "",
             "| row | seeds | FM loss, primary | minus the bound, across seeds (95 %) | anti − corr, per seed (95 % "
             "across episodes) | anti − corr, across seeds (95 %) | sampled chunk error, primary | removed | swapped "
             "| other episode | EPE t-8 px |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for row in ROWS:
        rs = sorted((d for d in with_anti if d["row"] == row), key=lambda r: r["seed"])
        if not rs:
            continue
        sides = {"c": rs, "a": [{**r, **r[ANTI]} for r in rs]}  # the anticorrelated measures in place

        def both(f):
            return f"{f(sides['c'])} → {f(sides['a'])}"

        def excess(side):
            means = [e[0] for e in (bound_excess(r["heldout"]) for r in side) if e is not None]
            return format_interval(means, signed=True)

        def split_of(key):
            return lambda side: interval([primary_split(r["heldout"])[key] for r in side])

        def diag(c):
            return lambda side: pct([r["diagnose"][c]["rel"] for r in side if c in r["diagnose"]])

        def epe(side):
            e = [r["flow_epe"] for r in side if r["flow_epe"]]
            return f"{np.mean([x[next(iter(x))]['model'] for x in e]):.1f}" if e else "–"

        changes = [flip_change(r) for r in rs]
        per = " / ".join(f"{m:+.4f} ± {h:.4f}" for m, h in changes)
        across = format_interval([m for m, _ in changes], signed=True) if len(changes) > 1 else "–"
        lines.append(
            f"| {row} | {len(rs)} | {both(split_of('flow_matching_loss'))} | {both(excess)} | {per} | {across} | "
            f"{both(split_of('sampled_error'))} | "
            f"{both(diag('removed'))} | {both(diag('swapped'))} | {both(diag('other_episode'))} | {both(epe)} |")
    return lines


def precision_table(done: list[dict], oracle: dict | None) -> list[str]:
    """How precisely the eval rollouts' chunks are executed, apart from their direction (replan_directions
    read over every replan): one line per row, averaged over its seeds, and the single-frame oracle's (one table
    is one amplitude: table refuses a mix)."""
    from lerobot_temporalflow.experiments.so101_sweep_analysis import demo_roughness
    from lerobot_temporalflow.sim.so101_sweep import PAN_END, end_tolerance

    amplitude = done[0].get("pan_end") or PAN_END

    rows = [(row, [r["eval"]["replans"] for r in done if r["row"] == row
                   and "roughness_rad" in r["eval"].get("replans", {})]) for row in ROWS]
    rows = [(row, reps) for row, reps in rows if reps]
    if oracle is not None and "roughness_rad" in oracle["replans"]:
        rows.append(("single-frame oracle", [oracle["replans"]]))
    if not rows:
        return []
    lines = ["", f"Closed-loop precision (radians of pan over the eval rollouts' chunks, mean over seeds; an end counts "
                 f"within {end_tolerance(amplitude):.3g}): the chunk's RMS distance to the demonstration at the replans that start at "
                 f"an end (one way only: one frame is enough) and away from the ends (to the right-way "
                 f"continuation), and the RMS second difference inside each chunk (the demonstration's own: "
                 f"{demo_roughness(pan_end=amplitude):.3f}).", "",
             "| row | replans at an end | RMSE at an end | RMSE away from the ends | roughness |", "|---|---|---|---|---|"]
    for row, reps in rows:
        lines.append(f"| {row} | {sum(p['at_end_replans'] for p in reps)} | "
                     f"{np.mean([p['at_end_rmse_rad'] for p in reps]):.3f} | "
                     f"{np.mean([p['chunk_rmse_rad'] for p in reps]):.3f} | "
                     f"{np.mean([p['roughness_rad'] for p in reps]):.3f} |")
    return lines


# ------------------------------------------------------------------------------------------------ earlier checkpoints
def earlier_checkpoints_table(results: Path | None) -> list[str]:
    """The rows at earlier checkpoints (--offline-at): the primary flow-matching loss minus the bound across seeds,
    and the paired comparisons, per step."""
    if results is None or not Path(results).is_dir():
        return []
    kept = [json.loads(p.read_text()) for p in sorted(Path(results).glob("*_seed*_at*.json")) if AT_STEP.search(p.name)]
    if not kept:
        return []
    lines = ["", "At earlier checkpoints of the same trainings (`--offline-at`; the same held-out frames and draws):",
             "", "| step | row | seeds | FM loss, primary | minus the bound, across seeds (95 %) |",
             "|---|---|---|---|---|"]
    steps = sorted({d["steps"] for d in kept})
    for step in steps:
        for row in ROWS:
            rs = sorted((d for d in kept if d["steps"] == step and d["row"] == row), key=lambda r: r["seed"])
            if not rs:
                continue
            means = [e[0] for e in (bound_excess(r["heldout"]) for r in rs) if e is not None]
            across = format_interval(means, signed=True)
            lines.append(f"| {step} | {row} | {len(rs)} | "
                         f"{interval([primary_split(r['heldout'])['flow_matching_loss'] for r in rs])} | {across} |")
    for step in steps:
        at = [d for d in kept if d["steps"] == step]
        compared = comparison_table(at)
        if compared:
            lines += ["", f"Paired by seed and frame at step {step}:", "", compared]
    return lines
