"""REPORT.md text from a run summary: the paper's Table 1 and Table 2 layouts with the paper's
numbers beside ours, training, frozen-encoder and Stage-III tables, figures and notes.

Pure text formatting of the summary, so the same summary always gives the same bytes.
"""

from __future__ import annotations

from typing import Any, Sequence

from . import paper
from .summary import BASELINES, CONFIGS, FULL, GRPO_STREAMS, METRICS, RATES_WITH_INTERVALS, RIDGE_RECORDS, SPLITS, VARIANTS

VARIANT_LABEL = {"3d": "WNM-3D", "2d": "WNM-2D"}
BASELINE_LABEL = {"random": "Random agent", "forward": "Forward agent", "oracle": "Oracle (A* expert)",
                  "bc": "BC (same data, same budget)"}
HEADS = {"TL": "TL", "NE": "NE ↓", "OS": "OS ↑", "SR": "SR ↑", "SPL": "SPL ↑"}
MISSING = "-"
CHECK = "✓"


def fmt_metric(metrics: dict[str, Any] | None, key: str) -> str:
    """Ours: metres with 2 decimals, rates in percent with 1; '-' not run, 'n/a' nothing scoreable."""
    if metrics is None:
        return MISSING
    value = metrics.get(key)
    if value is None:
        return "n/a"
    return f"{value:.2f}" if key in ("TL", "NE") else f"{100 * value:.1f}"


def fmt_cell(metrics: dict[str, Any] | None, key: str) -> str:
    """A table cell of ours: :func:`fmt_metric`, with the 95 % Wilson interval after an OS or SR."""
    text = fmt_metric(metrics, key)
    interval = metrics.get(f"{key}_ci95") if metrics is not None and key in RATES_WITH_INTERVALS else None
    if not interval or metrics.get(key) is None:
        return text
    return f"{text} ({100 * interval[0]:.1f}–{100 * interval[1]:.1f})"


def fmt_rate(value: float | None, count: int | None = None) -> str:
    """A probe or label share in percent, with the number of states it is a share of."""
    if value is None:
        return MISSING if count is None else "n/a (0)"
    return f"{100 * value:.1f}" + ("" if count is None else f" ({count})")


def fmt_paper(row: dict[str, float], key: str) -> str:
    return f"*{row[key]:.1f}*"


def fmt_number(value: float | None, digits: int = 4) -> str:
    if value is None:
        return MISSING
    if value != 0 and (abs(value) >= 1e4 or abs(value) < 1e-3):
        return f"{value:.3e}"
    return f"{value:.{digits}f}"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]], align: Sequence[str]) -> list[str]:
    marks = {"l": ":---", "c": ":---:", "r": "---:"}
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(marks[a] for a in align) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return lines


def _metric_cells(by_split: dict[str, Any], paper: bool = False) -> list[str]:
    if paper:
        return [fmt_paper(by_split[s], k) for s in SPLITS for k in METRICS]
    return [fmt_cell(by_split[s], k) for s in SPLITS for k in METRICS]


def _metric_header() -> list[str]:
    return [f"{s.capitalize()} {HEADS[k]}" for s in SPLITS for k in METRICS]


def table1(summary: dict[str, Any]) -> list[str]:
    rows = [[BASELINE_LABEL[a], *_metric_cells(summary["baselines"][a])] for a in BASELINES]
    for v in ("2d", "3d"):
        rows.append([f"**{VARIANT_LABEL[v]}** (ours, full curriculum)", *_metric_cells(summary["methods"][v][FULL])])
    for name, by_split in summary["paper"]["table1"].items():
        rows.append([f"*{name}, paper*", *_metric_cells(by_split, paper=True)])
    return _table(["Method", *_metric_header()], rows, ["l"] + ["r"] * 2 * len(METRICS))


def table2(summary: dict[str, Any]) -> list[str]:
    rows = []
    for v in VARIANTS:
        for c in CONFIGS:
            marks = [CHECK if on else "" for on in c.stages]
            rows.append([f"{VARIANT_LABEL[v]}", *marks, f"ours (`{c.name}`)",
                         *_metric_cells(summary["methods"][v][c.name])])
            rows.append(["", "", "", "", "*paper*", *_metric_cells(summary["paper"]["table2"][v][c.name], paper=True)])
    return _table(["Model", "A* SFT", "DAgger-SFT", "DanceGRPO", "Source", *_metric_header()], rows,
                  ["l", "c", "c", "c", "l"] + ["r"] * 2 * len(METRICS))


def training_table(summary: dict[str, Any]) -> list[str]:
    rows = []
    for v in VARIANTS:
        for c in CONFIGS:
            t = summary["training"][v][c.name]
            labels = t.get("stop_labels")
            stop = MISSING if labels is None else fmt_rate(labels["share"], labels["samples"])
            if not t["logged_steps"]:
                rows.append([VARIANT_LABEL[v], f"`{c.name}`", c.kind, MISSING, MISSING, MISSING, MISSING, MISSING, stop])
                continue
            steps = f"{t['logged_steps']}" + ("" if t["finished"] else " (unfinished)")
            second = "action_loss" if c.kind == "sft" else "loss_nav"
            rows.append([VARIANT_LABEL[v], f"`{c.name}`", c.kind, steps, fmt_number(t["first"].get("loss")),
                         fmt_number(t["final"].get("loss")), fmt_number(t["final"].get(second)),
                         fmt_number(t["final"].get("grad_norm")), stop])
    return _table(["Model", "Configuration", "Trainer", "Steps", "First loss", "Final loss",
                   "Final action / nav loss", "Final grad norm", "STOP labels, % (samples)"], rows,
                  ["l", "l", "l", "r", "r", "r", "r", "r", "r"])


def probe_table(summary: dict[str, Any]) -> list[str]:
    """The learnability probe per checkpoint: STOP at the demonstrations' ends, false STOP far from
    the goal and first-chunk yaw sign, seen and unseen, each with the number of states behind it."""
    rows = []
    entries = [(BASELINE_LABEL["bc"], "`bc`", summary["probes"]["baselines"]["bc"])]
    entries += [(VARIANT_LABEL[v], f"`{c.name}`", summary["probes"][v][c.name]) for v in VARIANTS for c in CONFIGS]
    for model, config, probe in entries:
        cells = []
        for s in SPLITS:
            r = probe.get(s) if probe is not None else None
            if r is None:
                cells += [MISSING] * 3
                continue
            cells += [fmt_rate(r["stop_at_end"], r["end_states"]), fmt_rate(r["false_stop"], r["far_states"]),
                      fmt_rate(r["yaw_sign"], r["turn_states"])]
        rows.append([model, config, *cells])
    head = [f"{s.capitalize()} {h}" for s in SPLITS for h in ("STOP at end ↑", "false STOP ↓", "yaw sign ↑")]
    return _table(["Model", "Configuration", *head], rows, ["l", "l"] + ["r"] * 6)


def grpo_table(summary: dict[str, Any]) -> list[str]:
    rows = []
    for v in VARIANTS:
        for c in CONFIGS:
            if c.kind != "grpo":
                continue
            t = summary["training"][v][c.name]
            f = t["final"]
            if not t["logged_steps"]:
                rows.append([VARIANT_LABEL[v], f"`{c.name}`", *[MISSING] * 8])
                continue
            rows.append([
                VARIANT_LABEL[v], f"`{c.name}`", str(t["logged_steps"]),
                " / ".join(fmt_number(f.get(f"{q}_reward_mean"), 3) for q in GRPO_STREAMS),
                " / ".join(fmt_number(f.get(f"{q}_group_std"), 3) for q in GRPO_STREAMS),
                " / ".join(fmt_number(f.get(f"{q}_zero_spread"), 2) for q in GRPO_STREAMS),
                fmt_number(f.get("action_diversity"), 3),
                " / ".join(fmt_number(f.get(k), 3) for k in ("ratio_visual_mean", "ratio_action_mean")),
                " / ".join(fmt_number(f.get(k), 3) for k in ("clip_frac_visual", "clip_frac_action")),
                fmt_number(f.get("grad_norm"), 3),
            ])
    return _table(["Model", "Configuration", "Updates", "Reward mean (vis / nav / stop)",
                   "Group std (vis / nav / stop)", "Zero-spread (vis / nav / stop)", "Action diversity",
                   "Ratio (vis / act)", "Clip frac (vis / act)", "Grad norm"], rows,
                  ["l", "l", "r", "r", "r", "r", "r", "r", "r", "r"])


def ridge_table(summary: dict[str, Any]) -> list[str]:
    rows = []
    for v in VARIANTS:
        for records, config in RIDGE_RECORDS.items():
            r = summary["flow_ridges"][v][records]
            if r is None:
                rows.append([VARIANT_LABEL[v], f"`{records}` (for `{config}`)", *[MISSING] * 5])
                continue
            rows.append([
                VARIANT_LABEL[v], f"`{records}` (for `{config}`)", f"{r['clips']} ({r['moving_clips']} moving)",
                fmt_number(r["translation_cosine_mean"], 3), fmt_number(r["shuffled_translation_cosine_mean"], 3),
                fmt_number(r["positive_cosine_ratio"], 3), fmt_number(r["yaw_sign_accuracy"], 3),
            ])
    return _table(["Model", "Records", "Validation clips", "Translation cosine", "Shuffled pairs",
                   "Positive-cosine ratio", "Yaw sign accuracy"], rows, ["l", "l", "r", "r", "r", "r", "r"])


def encoder_table(summary: dict[str, Any]) -> list[str]:
    """The frozen encoders' held-out scores beside what a predictor that ignores the pixels scores."""
    vae, geo = summary["encoders"]["vae"] or {}, summary["encoders"]["geometry"] or {}
    rows = [
        ["VAE", "PSNR (dB) / SSIM", f"{fmt_number(vae.get('psnr'), 2)} / {fmt_number(vae.get('ssim'), 3)}", MISSING],
        ["Geometry", "depth AbsRel (a constant depth)", fmt_number(geo.get("depth_absrel"), 3),
         fmt_number(geo.get("depth_absrel_constant"), 3)],
        ["Geometry", "pose translation error, m (identity pose)", fmt_number(geo.get("pose_translation_error_m"), 2),
         fmt_number(geo.get("pose_translation_error_identity_m"), 2)],
        ["Geometry", "pose yaw error, deg (identity pose)", fmt_number(geo.get("pose_yaw_error_deg"), 1),
         fmt_number(geo.get("pose_yaw_error_identity_deg"), 1)],
    ]
    return _table(["Encoder", "Held-out measure (baseline)", "Pretrained", "Baseline"], rows, ["l", "l", "r", "r"])


def _probe_far(summary: dict[str, Any]) -> str:
    probes = [p for group in summary["probes"].values() for p in group.values() if p is not None]
    far = sorted({p["far_m"] for p in probes if p.get("far_m") is not None})
    return " / ".join(f"{f:g}" for f in far) if far else "`eval.probe_far_m`"


def render(summary: dict[str, Any], figures: dict[str, str], notes: Sequence[str]) -> str:
    """The whole report; ``figures`` maps a caption to a path relative to REPORT.md."""
    recipe = summary["recipe"] or "unknown"
    ep = summary["episodes"]
    episodes = ", ".join(f"{ep[s]} {s}" for s in SPLITS if ep.get(s) is not None) or "no"
    hashes = ", ".join(f"{group} `{h}`" for group, h in summary["recipe_hashes"].items()) or "no evaluation yet"
    hashes = f"hashes: {hashes}" if summary["recipe_hashes"] else hashes
    level = summary.get("level")
    on = f" on the `{level}` level" if level else ""
    lines = [
        f"# wnm3d report: recipe `{recipe}`",
        "",
        f"Recipe `{recipe}` ({hashes}), evaluation seed {summary['seed'] or '-'}, "
        f"{episodes} episodes of the frozen `homes` splits{on} (`sim/levels.py`), closed loop with "
        "receding-horizon replanning. "
        "TL and NE are in metres, OS, SR and SPL in percent; `-` marks a piece not run yet. "
        "Beside each of our OS and SR, in brackets, its 95 % Wilson interval over the scored episodes. "
        "*Italic* rows are the paper's GN-Bench numbers (Tables 1 and 2 of the paper), for reference only: "
        "another benchmark at another model scale.",
        "",
        f"## Table 1: closed-loop navigation{on}",
        "",
        *table1(summary),
        "",
        f"## Table 2: training-stage ablation{on}",
        "",
        *table2(summary),
        "",
        "## Training",
        "",
        "Losses from each checkpoint folder's `metrics.jsonl`; final values are means over the last 10% of the steps.",
        "",
        *training_table(summary),
        "",
        "The frozen encoders on episodes held out from their pretraining (`pretrain-vae`, `pretrain-geo`). "
        "A score at its baseline means the encoder carries none of that quantity into the prefix.",
        "",
        *encoder_table(summary),
        "",
        "## Learnability probe",
        "",
        "Open-loop plans of each checkpoint on the expert's demonstrations of the first episodes of each frozen "
        "split (`wnm3d probe`, `rollout/probe.py`): how often the harness's STOP rule stops the first chunk at "
        "a demonstration's last frame, how often it stops at states with more than "
        f"{_probe_far(summary)} m of expert route left, and how often the first chunk turns the expert's way "
        "where the expert turns (50 % is chance). Percent, with the number of states in brackets. "
        "They say where a policy fails before SR does.",
        "",
        *probe_table(summary),
        "",
        "## Stage III diagnostics",
        "",
        "Means over the last 10% of the DanceGRPO updates. A group with zero reward spread gives no advantage; "
        "the policy ratios should stay near 1 and the clip fractions small.",
        "",
        *grpo_table(summary),
        "",
        "Flow-action ridges (`fit-flow-ridge`), validated on clips of episodes held out from the fit. "
        "*The paper's code on GN-Bench: translation cosine {translation_cosine_mean:.2f}, "
        "{shuffled_translation_cosine_mean:.2f} with shuffled pairs, positive-cosine ratio {positive_cosine_ratio:.2f}, "
        "yaw sign accuracy {yaw_sign_accuracy:.2f}.*".format(**paper.FLOW_RIDGE),
        "",
        *ridge_table(summary),
        "",
        "## Figures",
        "",
    ]
    for caption, path in figures.items():
        lines += [f"### {caption}", "", f"![{caption}]({path})", ""]
    if not figures:
        lines += ["No figures were drawn.", ""]
    lines += ["## Notes", ""]
    lines += [f"- {n}" for n in notes]
    if summary["missing"]:
        lines.append(f"- Not run yet ({len(summary['missing'])}): " + "; ".join(summary["missing"]) + ".")
    else:
        lines.append("- Every configuration of the ablation and every baseline is present.")
    lines += [f"- {i}." for i in summary["issues"]]
    return "\n".join(lines).rstrip("\n") + "\n"
