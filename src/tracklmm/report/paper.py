"""The paper's published numbers, in one place: what the docs show of them is rendered from here.

"Tracking Meets Large Multimodal Models for Driving Scenario Understanding": real
DriveLM-nuScenes, the ChatGPT judge, LLaMA-2-7B on RTX A6000 GPUs. Our synthetic world and
stand-in judge are never comparable with these; they give the shape to reproduce.
"""

from __future__ import annotations

COLUMNS = ("Acc", "ChatGPT", "B1", "ROUGE-L", "CIDEr", "Match", "Final")

# DriveLM-nuScenes; the final score is the DriveLM challenge formula.
DRIVELM_NUSCENES = {
    ("val", "DriveLM"): (0.454, 55.272, 0.680, 0.672, 0.006, 33.750, 0.464),
    ("val", "DriveLM + video"): (0.667, 56.000, 0.670, 0.676, 0.014, 39.250, 0.519),
    ("val", "ours"): (0.818, 67.090, 0.730, 0.734, 0.140, 43.500, 0.611),
    ("test", "DriveLM"): (0.501, 51.396, 0.614, 0.658, 0.033, 17.883, 0.421),
    ("test", "DriveLM + video"): (0.523, 55.352, 0.706, 0.701, 0.040, 29.074, 0.472),
    ("test", "ours"): (0.596, 58.438, 0.724, 0.721, 0.044, 35.730, 0.515),
}

# DriveLM-CARLA (train Town12, test Town13): the three-term final score, no Match.
DRIVELM_CARLA_FINAL = {"DriveLM": 0.714, "ours": 0.751}

# Ablations on val, final score.
ABLATIONS = {
    "encoders": {
        "one shared encoder, object tracks": 0.465,
        "one shared encoder, object + ego": 0.470,
        "separate encoders, object + ego": 0.541,
    },
    "pretraining": {"none": 0.541, "trajectory encoder": 0.577, "both encoders": 0.596},
    "track mixing": {"GT only": 0.541, "p = 0.5": 0.576, "p = 0.25": 0.586, "p = 0.25 + pretrained": 0.612},
}

# Seconds per prompt on an RTX A6000 (LLaMA-2-7B): the 5-frame video doubles the visual tokens;
# tracks add the detector and tracker (0.0625 s + 0.018 s for 5 frames).
SECONDS_PER_PROMPT = {"image": 3.72, "video": 7.44, "tracks": 3.80}


def render() -> str:
    """The docs' block of the paper's numbers (Markdown)."""
    lines = ["| set | method | " + " | ".join(COLUMNS) + " |", "|---|---|" + "---|" * len(COLUMNS)]
    for (split, method), values in DRIVELM_NUSCENES.items():
        lines.append(f"| {split} | {method} | " + " | ".join(f"{value:.3f}" for value in values) + " |")
    lines += ["", "DriveLM-CARLA (three-term final score, no Match): "]
    lines[-1] += ", ".join(f"{method} {score:.3f}" for method, score in DRIVELM_CARLA_FINAL.items()) + "."
    lines += ["", "| ablation (val) | setting | final |", "|---|---|---|"]
    for ablation, settings in ABLATIONS.items():
        lines += [f"| {ablation} | {setting} | {score:.3f} |" for setting, score in settings.items()]
    lines += ["", "Seconds per prompt on an RTX A6000: "]
    lines[-1] += ", ".join(f"{variant} {seconds:.2f}" for variant, seconds in SECONDS_PER_PROMPT.items()) + "."
    return "\n".join(lines) + "\n"
