"""Pseudo-expert datasets are validated before anything is written."""

from pathlib import Path

import numpy as np
import pytest

from lerobot_sd2ail.datasets import DatasetValidationError
from lerobot_sd2ail.synthetic import PseudoExperts, write_pseudo_expert_dataset


@pytest.mark.parametrize("change, message", [
    (lambda d: d.confidence.__setitem__(3, np.nan), "'confidence' has 1 NaN/inf values"),
    (lambda d: setattr(d, "confidence", d.confidence[:7]), r"'confidence' has shape \(7,\) but there are 8 samples"),
    (lambda d: setattr(d, "confidence", d.confidence.reshape(8, 1)), r"'confidence' has shape \(8, 1\) but there"),
    (lambda d: setattr(d, "generated_at_step", d.generated_at_step[:5]),
     r"'generated_at_step' has shape \(5,\) but there are 8 samples"),
])
def test_bad_pseudo_experts_are_refused_before_anything_is_written(tmp_path: Path, change, message: str):
    rng = np.random.default_rng(0)
    data = PseudoExperts(rng.normal(size=(8, 11)).astype(np.float32), rng.uniform(-1, 1, (8, 3)).astype(np.float32),
                         np.full(8, 0.5, np.float32), np.zeros(8, np.int64))
    change(data)
    with pytest.raises(DatasetValidationError, match=message):
        write_pseudo_expert_dataset(data, "local/bad", tmp_path / "bad", "Hopper-v5", {}, {"generated_by": "a test"})
    assert not (tmp_path / "bad").exists()
