"""The HistReNeRF paper's Tables 2 and 4, transcribed number for number, and the baseline behind each row.

Table 2 (LaTeX label ``tab:results_all``): mean translation error (MTE, metres) and mean angular error
(MAE, degrees) per method and scene. Table 4 (label ``tab:recall``): cumulative localisation recall (percent)
at the angular thresholds ``RECALL_ROTATION_DEG`` (degrees) and the translation thresholds
``RECALL_TRANSLATION_M`` (metres), per scene and method.

These are the paper's own numbers, measured by the paper on its own three scenes (Arc de Triomphe,
Brandenburg Gate, Piazza del Duomo: ``PAPER_SCENES``), not on any scene this toolkit builds; nothing here
is recomputed. ``histscene baseline publish`` shows them beside the figures the matching baselines reach on
the published scene (``histscene.evaluation.paper_tables``).
"""

from __future__ import annotations

PAPER_SCENES: tuple[str, ...] = ("Arc", "Brandenburg", "Duomo")  # the paper's column order
TABLE2_LABEL = "tab:results_all"
TABLE4_LABEL = "tab:recall"
# Table 4's columns, in order: six angular thresholds (degrees), then seven translation thresholds (metres)
RECALL_ROTATION_DEG: tuple[float, ...] = (5.0, 15.0, 30.0, 45.0, 60.0, 90.0)
RECALL_TRANSLATION_M: tuple[float, ...] = (0.5, 1.0, 2.5, 4.0, 5.0, 7.5, 10.0)

# Table 2 row -> the paper's "Setting" column
TABLE2_SETTING: dict[str, str] = {
    "IFFNeRF": "Historic — no adaptation",
    "IFFNeRF + iNeRF": "Historic — no adaptation",
    "HistReNeRF": "Historic — domain transfer",
    "HistReNeRF + iNeRF": "Historic — domain transfer",
    "Img. CycleGAN": "Historic — domain transfer",
    "Img. CycleGAN + iNeRF": "Historic — domain transfer",
    "Img. CUT": "Historic — domain transfer",
    "Img. CUT + iNeRF": "Historic — domain transfer",
    "Img. UNIT": "Historic — domain transfer",
    "Img. UNIT + iNeRF": "Historic — domain transfer",
    "Img. MUNIT": "Historic — domain transfer",
    "Img. MUNIT + iNeRF": "Historic — domain transfer",
}

# Table 2 row -> scene -> (MTE in metres, MAE in degrees), in the paper's row order
TABLE2_MTE_MAE: dict[str, dict[str, tuple[float, float]]] = {
    "IFFNeRF": {"Arc": (6.624, 71.7), "Brandenburg": (4.712, 23.4), "Duomo": (1.783, 85.5)},
    "IFFNeRF + iNeRF": {"Arc": (6.818, 81.5), "Brandenburg": (5.279, 35.7), "Duomo": (2.234, 71.0)},
    "HistReNeRF": {"Arc": (6.608, 69.6), "Brandenburg": (3.912, 23.4), "Duomo": (1.589, 58.6)},
    "HistReNeRF + iNeRF": {"Arc": (6.608, 76.4), "Brandenburg": (4.708, 29.2), "Duomo": (1.902, 68.9)},
    "Img. CycleGAN": {"Arc": (7.179, 88.6), "Brandenburg": (4.809, 25.6), "Duomo": (1.799, 72.3)},
    "Img. CycleGAN + iNeRF": {"Arc": (6.966, 103.5), "Brandenburg": (5.703, 42.6), "Duomo": (1.973, 64.0)},
    "Img. CUT": {"Arc": (7.007, 90.9), "Brandenburg": (4.543, 28.2), "Duomo": (1.812, 80.7)},
    "Img. CUT + iNeRF": {"Arc": (7.079, 106.1), "Brandenburg": (5.323, 38.8), "Duomo": (1.961, 90.9)},
    "Img. UNIT": {"Arc": (7.337, 112.5), "Brandenburg": (5.427, 30.8), "Duomo": (1.984, 85.0)},
    "Img. UNIT + iNeRF": {"Arc": (7.483, 111.0), "Brandenburg": (6.108, 39.6), "Duomo": (2.062, 80.7)},
    "Img. MUNIT": {"Arc": (8.548, 118.1), "Brandenburg": (7.608, 33.9), "Duomo": (3.071, 121.8)},
    "Img. MUNIT + iNeRF": {"Arc": (8.686, 124.7), "Brandenburg": (7.441, 38.3), "Duomo": (3.238, 119.1)},
}

# Table 4 row -> scene -> 13 recalls in percent: RECALL_ROTATION_DEG, then RECALL_TRANSLATION_M
TABLE4_RECALL_PCT: dict[str, dict[str, tuple[float, ...]]] = {
    "No DT": {
        "Arc": (3.8, 34.6, 50.0, 57.7, 57.7, 57.7, 0.0, 0.0, 0.0, 15.4, 23.1, 73.1, 80.8),
        "Brandenburg": (0.0, 22.2, 77.8, 94.4, 94.4, 100.0, 0.0, 0.0, 16.7, 55.6, 77.8, 88.9, 100.0),
        "Duomo": (0.0, 6.7, 6.7, 26.7, 33.3, 66.7, 0.0, 13.3, 80.0, 100.0, 100.0, 100.0, 100.0),
    },
    "Img. CycleGAN": {
        "Arc": (0.0, 19.2, 26.9, 34.6, 38.5, 46.2, 0.0, 0.0, 0.0, 11.5, 26.9, 65.4, 80.8),
        "Brandenburg": (0.0, 22.2, 77.8, 94.4, 94.4, 100.0, 0.0, 0.0, 16.7, 55.6, 66.7, 100.0, 100.0),
        "Duomo": (0.0, 6.7, 20.0, 26.7, 40.0, 66.7, 13.3, 26.7, 73.3, 100.0, 100.0, 100.0, 100.0),
    },
    "Img. CUT": {
        "Arc": (3.8, 15.4, 26.9, 34.6, 34.6, 42.3, 0.0, 0.0, 0.0, 0.0, 23.1, 61.5, 92.3),
        "Brandenburg": (0.0, 27.8, 66.7, 88.9, 94.4, 100.0, 0.0, 0.0, 0.0, 50.0, 77.8, 100.0, 100.0),
        "Duomo": (0.0, 6.7, 13.3, 20.0, 33.3, 46.7, 0.0, 26.7, 86.7, 100.0, 100.0, 100.0, 100.0),
    },
    "Img. UNIT": {
        "Arc": (0.0, 15.4, 15.4, 15.4, 23.1, 26.9, 0.0, 0.0, 0.0, 3.8, 15.4, 53.8, 92.3),
        "Brandenburg": (0.0, 0.0, 50.0, 94.4, 94.4, 100.0, 0.0, 0.0, 11.1, 33.3, 44.4, 94.4, 94.4),
        "Duomo": (0.0, 0.0, 6.7, 6.7, 13.3, 46.7, 6.7, 6.7, 60.0, 80.0, 100.0, 100.0, 100.0),
    },
    "Img. MUNIT": {
        "Arc": (0.0, 11.5, 23.1, 23.1, 23.1, 34.6, 0.0, 0.0, 7.7, 11.5, 11.5, 34.6, 61.5),
        "Brandenburg": (0.0, 0.0, 44.4, 77.8, 88.9, 100.0, 0.0, 0.0, 0.0, 0.0, 5.6, 66.7, 94.4),
        "Duomo": (0.0, 0.0, 0.0, 0.0, 6.7, 26.7, 0.0, 0.0, 33.3, 73.3, 93.3, 100.0, 100.0),
    },
    "Emb. CycleGAN": {
        "Arc": (3.8, 38.5, 57.7, 57.7, 57.7, 69.2, 0.0, 0.0, 3.8, 19.2, 34.6, 65.4, 88.5),
        "Brandenburg": (0.0, 22.2, 72.2, 94.4, 94.4, 100.0, 0.0, 0.0, 27.8, 50.0, 72.2, 94.4, 100.0),
        "Duomo": (0.0, 0.0, 26.7, 33.3, 53.3, 73.3, 0.0, 26.7, 93.3, 93.3, 100.0, 100.0, 100.0),
    },
}

# Table 4 row -> the Table 2 row of the same method (Table 4 names the first and last rows differently)
TABLE2_ROW_OF: dict[str, str] = {
    "No DT": "IFFNeRF",
    "Img. CycleGAN": "Img. CycleGAN",
    "Img. CUT": "Img. CUT",
    "Img. UNIT": "Img. UNIT",
    "Img. MUNIT": "Img. MUNIT",
    "Emb. CycleGAN": "HistReNeRF",
}

# paper row (of either table) -> the registered baseline (baselines/registry.py) that implements it; None
# would mark a row that no registered baseline implements ("no baseline" in paper_tables.md; none at present)
BASELINE_OF: dict[str, str | None] = {
    "IFFNeRF": "no_adaptation",
    "IFFNeRF + iNeRF": "no_adaptation+inerf",
    "HistReNeRF": "histrenerf",
    "HistReNeRF + iNeRF": "histrenerf+inerf",
    "Img. CycleGAN": "cyclegan",
    "Img. CycleGAN + iNeRF": "cyclegan+inerf",
    "Img. CUT": "cut",
    "Img. CUT + iNeRF": "cut+inerf",
    "Img. UNIT": "unit",
    "Img. UNIT + iNeRF": "unit+inerf",
    "Img. MUNIT": "munit",
    "Img. MUNIT + iNeRF": "munit+inerf",
    "No DT": "no_adaptation",
    "Emb. CycleGAN": "histrenerf",
}
