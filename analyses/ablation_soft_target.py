"""Reproduces the paper's Table "Ablation: soft-label target" (Sec. 3.3, Table 5a) in the compact
setting: RS-CL with soft targets from the current state (default), none (plain InfoNCE), the next
single action and the next action sequence (soft-DTW, gamma = 10), plus no regularization."""

from ablation import run_ablation

SETTINGS = [("baseline (no RS-CL)", {"rscl": False}),
            ("no soft label (InfoNCE)", {"soft_target": "none"}),
            ("next action sequence", {"soft_target": "next_action_seq"}),
            ("next single action", {"soft_target": "next_action"}),
            ("current state", {"soft_target": "state"})]
PAPER = {"baseline (no RS-CL)": 65.7, "no soft label (InfoNCE)": 67.3, "next action sequence": 66.7,
         "next single action": 66.8, "current state": 69.7}

if __name__ == "__main__":
    run_ablation("soft_target", SETTINGS, PAPER, "Ablation: soft-label target", "ablation_soft_target",
                 __doc__)
