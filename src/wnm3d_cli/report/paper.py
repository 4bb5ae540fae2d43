"""The paper's published GN-Bench numbers (Tables 1 and 2), shown beside ours for reference only.

They come from another benchmark (GN-Bench, 3DGS interiors) at another model scale, so they are a
yardstick for the shape of the results (which stage helps, by how much), not a target the embedded
recipes could hit. Units are the paper's: TL and NE in metres, OS, SR and SPL in percent.
"""

from __future__ import annotations

METRICS = ("TL", "NE", "OS", "SR", "SPL")


def _row(seen: tuple[float, ...], unseen: tuple[float, ...]) -> dict[str, dict[str, float]]:
    return {"seen": dict(zip(METRICS, seen)), "unseen": dict(zip(METRICS, unseen))}


# Table 1 (tab:GN-Bench): the strongest prior methods and the two WNM variants (full curriculum).
TABLE1: dict[str, dict[str, dict[str, float]]] = {
    "InternNav(S2) (SFT, FPV)": _row((2.9, 7.1, 22.5, 22.4, 22.4), (2.9, 6.9, 24.9, 24.0, 23.7)),
    "GN-BAE (FPV)": _row((5.2, 4.9, 48.9, 46.4, 44.7), (5.0, 5.6, 43.6, 38.9, 37.3)),
    "GN-BAE (BEV + FPV)": _row((5.2, 4.3, 59.3, 58.6, 58.6), (4.0, 5.8, 40.2, 38.5, 38.2)),
    "WNM-2D": _row((7.9, 2.8, 80.7, 75.6, 72.9), (7.9, 4.8, 52.6, 45.9, 42.8)),
    "WNM-3D": _row((10.6, 1.9, 94.2, 88.7, 80.9), (10.2, 4.1, 62.2, 53.5, 46.6)),
}

# Table 2 (tab:training_stage_ablation), keyed by variant and by our configuration names.
TABLE2: dict[str, dict[str, dict[str, dict[str, float]]]] = {
    "3d": {
        "stage1": _row((7.0, 3.8, 61.2, 56.7, 54.4), (5.9, 5.0, 47.8, 43.1, 41.6)),
        "stage2": _row((13.9, 2.0, 92.9, 80.7, 66.6), (13.2, 4.3, 62.8, 49.7, 38.2)),
        "stage1grpo": _row((6.9, 4.6, 51.0, 47.1, 42.6), (6.1, 5.4, 44.2, 39.2, 36.0)),
        "stage3": _row((10.6, 1.9, 94.2, 88.7, 80.9), (10.2, 4.1, 62.2, 53.5, 46.6)),
    },
    "2d": {
        "stage1": _row((3.9, 5.2, 39.9, 38.2, 38.0), (3.7, 5.6, 37.2, 35.6, 35.3)),
        "stage2": _row((9.0, 3.0, 79.4, 70.9, 66.2), (8.9, 5.0, 51.9, 43.7, 39.1)),
        "stage1grpo": _row((3.6, 5.6, 35.7, 34.1, 33.8), (3.4, 6.0, 33.7, 31.8, 31.4)),
        "stage3": _row((7.9, 2.8, 80.7, 75.6, 72.9), (7.9, 4.8, 52.6, 45.9, 42.8)),
    },
}

# The flow-action ridge as the paper's reference code reports it on GN-Bench (validation clips).
FLOW_RIDGE: dict[str, float] = {
    "translation_cosine_mean": 0.81,
    "shuffled_translation_cosine_mean": 0.40,
    "positive_cosine_ratio": 0.95,
    "yaw_sign_accuracy": 0.63,
}
