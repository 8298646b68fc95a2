"""The paper's section IV as transcribed: its tables (`PAPER`), their headings and the
qualitative claim each one makes (`CLAIM_TEXT`). Plain data; `experiments.claims` judges
the claims, `experiments.report` renders the tables beside ours.
"""

from __future__ import annotations

# The paper's tables (section IV), transcribed from the seed paper; model keys as in
# registry.LABELS ("ned" = N-DPC, "dpcg" = DPCG-Net), categories as in dpcgjax ("watercraft" =
# the paper's "vessel"), ratios as fractions.
PAPER = {
    # Table I: EMD (x10) on ShapeNet, depth partials, per category (no mean column in the paper).
    "I": {
        "fc": {
            "chair": 1.897,
            "car": 1.573,
            "cabinet": 2.147,
            "airplane": 0.736,
            "sofa": 1.915,
            "lamp": 2.406,
            "table": 1.611,
            "watercraft": 1.418,
        },
        "folding": {
            "chair": 2.749,
            "car": 1.613,
            "cabinet": 1.787,
            "airplane": 1.406,
            "sofa": 2.224,
            "lamp": 3.208,
            "table": 1.757,
            "watercraft": 1.855,
        },
        "topnet": {
            "chair": 1.217,
            "car": 0.643,
            "cabinet": 0.918,
            "airplane": 0.712,
            "sofa": 1.189,
            "lamp": 2.19,
            "table": 0.827,
            "watercraft": 1.037,
        },
        "pcn": {
            "chair": 0.681,
            "car": 0.550,
            "cabinet": 0.707,
            "airplane": 0.388,
            "sofa": 0.724,
            "lamp": 0.846,
            "table": 0.601,
            "watercraft": 0.627,
        },
        "ned": {
            "chair": 0.638,
            "car": 0.531,
            "cabinet": 0.646,
            "airplane": 0.385,
            "sofa": 0.622,
            "lamp": 0.841,
            "table": 0.572,
            "watercraft": 0.605,
        },
        "dpcg": {
            "chair": 0.655,
            "car": 0.547,
            "cabinet": 0.611,
            "airplane": 0.392,
            "sofa": 0.597,
            "lamp": 0.868,
            "table": 0.576,
            "watercraft": 0.646,
        },
    },
    # Table II: EMD (x10) on the masking test, by missing ratio.
    "II": {
        "fc": {0.3: 1.701, 0.5: 1.739, 0.6: 1.809, 0.8: 1.984},
        "folding": {0.3: 2.016, 0.5: 2.176, 0.6: 2.325, 0.8: 2.531},
        "topnet": {0.3: 1.018, 0.5: 1.178, 0.6: 1.325, 0.8: 1.606},
        "pcn": {0.3: 0.627, 0.5: 0.731, 0.6: 0.825, 0.8: 1.049},
        "ned": {0.3: 0.590, 0.5: 0.665, 0.6: 0.747, 0.8: 0.936},
        "dpcg": {0.3: 0.611, 0.5: 0.652, 0.6: 0.695, 0.8: 0.845},
    },
    # Table III: EMD (x10) per category at 80 % missing, with the mean.
    "III": {
        "fc": {
            "chair": 2.309,
            "car": 1.635,
            "cabinet": 2.476,
            "airplane": 0.994,
            "sofa": 2.048,
            "lamp": 2.759,
            "table": 1.918,
            "watercraft": 1.733,
            "mean": 1.984,
        },
        "folding": {
            "chair": 3.164,
            "car": 2.104,
            "cabinet": 2.519,
            "airplane": 1.945,
            "sofa": 2.645,
            "lamp": 3.352,
            "table": 2.335,
            "watercraft": 2.182,
            "mean": 2.531,
        },
        "topnet": {
            "chair": 1.973,
            "car": 1.098,
            "cabinet": 1.682,
            "airplane": 1.317,
            "sofa": 1.228,
            "lamp": 2.753,
            "table": 1.22,
            "watercraft": 1.577,
            "mean": 1.606,
        },
        "pcn": {
            "chair": 1.246,
            "car": 0.701,
            "cabinet": 1.178,
            "airplane": 0.706,
            "sofa": 0.836,
            "lamp": 1.69,
            "table": 1.011,
            "watercraft": 1.028,
            "mean": 1.049,
        },
        "ned": {
            "chair": 1.112,
            "car": 0.718,
            "cabinet": 0.838,
            "airplane": 0.675,
            "sofa": 0.739,
            "lamp": 1.595,
            "table": 0.846,
            "watercraft": 0.962,
            "mean": 0.936,
        },
        "dpcg": {
            "chair": 0.982,
            "car": 0.636,
            "cabinet": 0.668,
            "airplane": 0.595,
            "sofa": 0.665,
            "lamp": 1.553,
            "table": 0.787,
            "watercraft": 0.871,
            "mean": 0.845,
        },
    },
    # Table IV: mean registration error on KITTI cars (rotation error in degrees, translation
    # error).
    "IV": {
        "partial": {"rotation": 14.09, "translation": 7.11},
        "dpcg": {"rotation": 7.36, "translation": 4.88},
    },
    # Table V: EMD (x10) with no feature loss, L1 (the default) and L2 in G's loss.
    "V": {
        "depth": {"none": 0.685, "l1": 0.611, "l2": 0.632},
        "mask80": {"none": 1.070, "l1": 0.845, "l2": 0.881},
    },
    # Table VI: EMD (x10) for the discriminator's chunk size d (depth: the four-digit values in
    # brackets).
    "VI": {
        "depth": {64: 0.6121, 128: 0.6113, 256: 0.6119},
        "mask80": {64: 0.850, 128: 0.845, 256: 0.861},
    },
    # Table VII: classification accuracy (%) of the masked input and of each model's completion.
    "VII": {
        "input": {0.3: 87.17, 0.5: 70.75, 0.6: 61.50, 0.8: 44.67},
        "fc": {0.3: 94.50, 0.5: 92.17, 0.6: 90.33, 0.8: 81.17},
        "folding": {0.3: 93.50, 0.5: 91.67, 0.6: 91.00, 0.8: 83.67},
        "topnet": {0.3: 95.00, 0.5: 92.58, 0.6: 91.58, 0.8: 84.25},
        "pcn": {0.3: 94.67, 0.5: 92.00, 0.6: 90.67, 0.8: 83.75},
        "ned": {0.3: 94.75, 0.5: 92.25, 0.6: 91.33, 0.8: 84.33},
        "dpcg": {0.3: 94.33, 0.5: 92.17, 0.6: 92.00, 0.8: 86.50},
    },
}
LOSS_SHORT = {"none": "No", "l1": "L1", "l2": "L2"}
PAPER_D = 128  # the paper's default d; Table VI's 64/128/256 are half, it and twice
HEADINGS = {
    "I": "Table I: EMD x10 per category on depth partials",
    "II": "Table II: EMD x10 on the masking test",
    "III": "Table III: EMD x10 per category at 80% missing",
    "IV": "Table IV: registration error on KITTI cars",
    "V": "Table V: feature loss of the generator",
    "VI": "Table VI: chunk size d of the discriminator",
    "VII": "Table VII: classification accuracy (%)",
}
CLAIM_TEXT = {
    "I": "On depth partials DPCG-Net is comparable to N-DPC",
    "II": "(a) The GAN's gain over N-DPC grows with the missing ratio",
    "III": "At 80% missing DPCG-Net has the lowest mean EMD",
    "IV": "(c) Completion cuts the ICP rotation and translation errors",
    "V": "(d) The L1 feature loss beats none and L2",
    "VI": "(e) The paper's d (128; here the preset's default) is best",
    "VII": (
        "(b) DPCG-Net's completion lifts classification accuracy over the raw input at every ratio"
    ),
}
