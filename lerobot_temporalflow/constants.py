"""Names shared by the label pipeline (producer) and the policy (consumer).

They are a contract with external tools: keep them exactly."""

FLOW_INTERVALS: tuple[int, ...] = (15, 8)  # rho, paper §III-B; also the default history offsets
POLICY_IMAGE_SIZE = 224  # pi05's policy plane (resize-with-pad target)
PATCH_SIZE = 14  # SigLIP So400m/14 patch -> 16x16 grid at 224
FLOW_GRID = POLICY_IMAGE_SIZE // PATCH_SIZE  # 16

FLOW_KEY_PREFIX = "observation.temporal_flow"


def flow_key(rho: int) -> str:
    """Per-frame (16,16,2) float32 label of interval rho: flow from t-rho to t, normalized by 224, x then y."""
    return f"{FLOW_KEY_PREFIX}.{rho}"


def flow_mask_key(rho: int) -> str:
    """Per-frame (16,16) bool/float mask of interval rho: coverage >= threshold (eq. patchflow)."""
    return f"{FLOW_KEY_PREFIX}.{rho}_mask"


def is_flow_label_key(key: str) -> bool:
    return key.startswith(FLOW_KEY_PREFIX + ".")


def flow_label_features(intervals: tuple[int, ...] = FLOW_INTERVALS) -> dict[str, dict]:
    """LeRobotDataset feature specs for the label keys (used by the sidecar attach and `add_features`)."""
    feats: dict[str, dict] = {}
    for rho in intervals:
        feats[flow_key(rho)] = {"dtype": "float32", "shape": (FLOW_GRID, FLOW_GRID, 2), "names": None}
        feats[flow_mask_key(rho)] = {"dtype": "float32", "shape": (FLOW_GRID, FLOW_GRID), "names": None}
    return feats
