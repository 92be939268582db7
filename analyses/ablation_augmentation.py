"""Reproduces the paper's Table "Ablation: augmentation" (Sec. 3.3, Table 5b) in the compact
setting: RS-CL with no augmentation, token cutoff, feature cutoff, span cutoff and view cutoff
(the default)."""

from ablation import run_ablation

SETTINGS = [("no augmentation", {"augmentation": "none"}), ("token cutoff", {"augmentation": "token"}),
            ("feature cutoff", {"augmentation": "feature"}), ("span cutoff", {"augmentation": "span"}),
            ("view cutoff", {"augmentation": "view"})]
PAPER = {"no augmentation": 65.3, "token cutoff": 66.3, "feature cutoff": 67.5, "span cutoff": 67.3,
         "view cutoff": 69.7}

if __name__ == "__main__":
    run_ablation("augmentation", SETTINGS, PAPER, "Ablation: augmentation", "ablation_augmentation",
                 __doc__)
