"""The labeller's coverage line and its low-coverage warning (issue 15 §4)."""

import numpy as np
import yaml
from lerobot_temporalflow.data.synthetic import LIBERO_YAML


def test_summary_warns_when_few_frames_have_a_valid_patch(dataset_copy, tmp_path):
    from lerobot_temporalflow.data.labelling import LOW_COVERAGE_WARNING, label_dataset

    raw = yaml.safe_load(LIBERO_YAML.read_text())
    T = np.asarray(raw["camera"]["T_cam_from_base"], float)
    T[0, 3] += 3.0  # the camera 3 m to the side: the robot renders off the image (a wrong calibration)
    raw["camera"]["T_cam_from_base"] = T.tolist()
    bad = tmp_path / "off_image.yaml"
    bad.write_text(yaml.safe_dump(raw))
    s = label_dataset(dataset_copy, bad, num_workers=1, progress=False)
    assert s.frames_with_valid_patch == {"8": 0.0, "15": 0.0} and s.low_coverage
    text = str(s)
    assert "frames with a valid patch rho=8: 0.0%, rho=15: 0.0%" in text
    assert f"< {LOW_COVERAGE_WARNING:.0%}" in text and "lerobot-temporalflow-check DATASET EMBODIMENT" in text


def test_summary_counts_frames_with_any_valid_patch(labelled_reference):
    root, s = labelled_reference
    for r in (8, 15):
        m = np.load(root / "temporal_flow" / f"mask_{r}.npy")
        ep = [(0, 30), (30, 52), (52, 78)]  # data_fixtures.EPISODE_LENGTHS
        frames = np.concatenate([m[a + r:b] for a, b in ep])  # frames t >= rho of each episode
        assert s.frames_with_valid_patch[str(r)] == frames.any(axis=(1, 2)).mean()
    assert not s.low_coverage and "WARNING" not in str(s)
