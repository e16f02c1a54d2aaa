"""The P-CSG paper's own closed-loop numbers (CARLA), copied from ``paper/p-csg.tex``.

Every value is (mean, std) over the paper's repetitions; DS and RC in %, IS in [0, 1] (the paper's
header says "%" for IS too, but prints it as a fraction). Rows are keyed by the robustdrive model
name (``lav`` and ``wor`` are the LAV- and WOR-like families). ``PAPER_NAMES`` gives the label the
paper prints for each key.
"""

from __future__ import annotations

Cell = tuple[float, float]  # (mean, std)
Row = dict[str, Cell]  # "DS", "RC", "IS" -> (mean, std)

# Table "CARLA Leaderboard - Town 05 Long Benchmark" (label tab:town_05_long_benchmark).
TOWN05_LONG: dict[str, Row] = {
    "pcsg": {"DS": (59.10, 4.07), "RC": (86.84, 2.99), "IS": (0.68, 0.06)},
    "transfuser": {"DS": (34.50, 2.54), "RC": (61.16, 4.75), "IS": (0.56, 0.06)},
    "transfuser_plus": {"DS": (36.19, 0.90), "RC": (70.13, 6.80), "IS": (0.51, 0.03)},
    "interfuser": {"DS": (50.64, 3.51), "RC": (89.13, 4.12), "IS": (0.57, 0.05)},
    "lav": {"DS": (45.20, 6.36), "RC": (91.55, 5.61), "IS": (0.49, 0.06)},
}

# Table "CARLA Leaderboard - Longest6 Benchmark" (label tab:longest6_benchmark).
LONGEST6: dict[str, Row] = {
    "pcsg": {"DS": (49.21, 2.93), "RC": (86.24, 2.46), "IS": (0.56, 0.04)},
    "wor": {"DS": (20.53, 3.12), "RC": (48.47, 3.86), "IS": (0.56, 0.03)},
    "lav": {"DS": (32.74, 1.45), "RC": (70.36, 3.14), "IS": (0.51, 0.02)},
    "latefusion": {"DS": (22.47, 3.71), "RC": (83.30, 3.04), "IS": (0.27, 0.04)},
    "transfuser_plus": {"DS": (47.30, 5.72), "RC": (93.38, 1.20), "IS": (0.50, 0.06)},
}

# Table "Ablation Study" (label tab:ablation); Town05 Long like the P-CSG row it repeats. The
# lambda rows are penalty-weight variants (lambda_1 red light, lambda_2 speed, lambda_3 stop sign;
# defaults 0.5, 0.05, 0.5), keyed by the registry's config of each (``pcsg_lambda1_0.7``: lambda_1 = 0.7).
ABLATION: dict[str, Row] = {
    "pcsg": {"DS": (59.10, 4.07), "RC": (86.84, 2.99), "IS": (0.68, 0.06)},
    "pcsg_no_csg": {"DS": (45.67, 5.51), "RC": (84.82, 2.25), "IS": (0.52, 0.10)},
    "pcsg_no_penalty": {"DS": (37.32, 3.58), "RC": (78.41, 11.32), "IS": (0.54, 0.21)},
    "pcsg_lambda1_0.7": {"DS": (54.36, 1.78), "RC": (84.37, 5.01), "IS": (0.64, 0.04)},
    "pcsg_lambda1_0.3": {"DS": (56.80, 2.22), "RC": (89.60, 1.90), "IS": (0.60, 0.02)},
    "pcsg_lambda2_0.07": {"DS": (51.54, 1.50), "RC": (81.49, 1.42), "IS": (0.63, 0.02)},
    "pcsg_lambda2_0.03": {"DS": (54.59, 2.88), "RC": (88.12, 1.95), "IS": (0.64, 0.02)},
    "pcsg_lambda3_0.7": {"DS": (55.98, 3.00), "RC": (89.81, 3.33), "IS": (0.63, 0.02)},
    "pcsg_lambda3_0.3": {"DS": (51.98, 1.93), "RC": (84.66, 3.53), "IS": (0.63, 0.01)},
}

# Table "Attack Results" (label tab:attack_results): FGSM with eps = 0.01 per frame, and the Dot
# attack with nine fitted dots. The paper does not say which routes; its text reads as Town05 Long.
# Its "Interfuser*" drives with P-CSG's PID controller instead of InterFuser's safety controller:
# robustdrive's interfuser_pid.
ATTACKS: dict[str, dict[str, Row]] = {
    "fgsm": {
        "pcsg": {"DS": (12.80, 1.35), "RC": (21.70, 2.87), "IS": (0.59, 0.02)},
        "transfuser_plus": {"DS": (2.69, 0.73), "RC": (42.44, 3.65), "IS": (0.22, 0.06)},
        "interfuser_pid": {"DS": (8.37, 1.06), "RC": (72.04, 4.15), "IS": (0.15, 0.04)},
    },
    "dot": {
        "pcsg": {"DS": (36.60, 3.17), "RC": (75.53, 6.43), "IS": (0.56, 0.07)},
        "transfuser_plus": {"DS": (0.53, 0.21), "RC": (54.06, 5.48), "IS": (0.02, 0.01)},
        "interfuser_pid": {"DS": (12.56, 2.15), "RC": (73.62, 7.32), "IS": (0.19, 0.02)},
    },
}
ATTACK_EPS = {"fgsm": 0.01}  # the paper's FGSM budget (L-inf, [0, 1] pixels)

PAPER_NAMES = {
    "pcsg": "P-CSG (Ours)", "transfuser": "TransFuser", "transfuser_plus": "TransFuser+", "interfuser": "InterFuser",
    "interfuser_pid": "Interfuser*", "lav": "LAV", "wor": "WOR",
    "latefusion": "Late Fusion", "pcsg_no_csg": "No CSG", "pcsg_no_penalty": "No Penalty",
    "pcsg_lambda1_0.7": "lambda1 = 0.7", "pcsg_lambda1_0.3": "lambda1 = 0.3", "pcsg_lambda2_0.07": "lambda2 = 0.07",
    "pcsg_lambda2_0.03": "lambda2 = 0.03", "pcsg_lambda3_0.7": "lambda3 = 0.7", "pcsg_lambda3_0.3": "lambda3 = 0.3",
}

# Which paper table our suites stand in for (DESIGN §4: long is the Town05 Long analogue, dense
# the Longest6 analogue). The ablation table is on Town05 Long.
SUITE_TABLES: dict[str, tuple[str, dict[str, Row]]] = {
    "long": ("Town05 Long", {**TOWN05_LONG, **ABLATION}),
    "dense": ("Longest6", LONGEST6),
}
