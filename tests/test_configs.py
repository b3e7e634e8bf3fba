"""One integer check for every settings dataclass: 2.5, True and values below the minimum are refused."""

import pytest

from gsff_plugin.config import BuildConfig, LocalizerConfig
from gsff_plugin.errors import InvalidConfigError
from gsff_plugin.pipelines.sfm_map import SfMConfig

FIELDS = [(BuildConfig, "anchors", 1), (BuildConfig, "seed", None), (LocalizerConfig, "num_keypoints", 1),
          (LocalizerConfig, "refine_iterations", 0), (SfMConfig, "num_keypoints", 1), (SfMConfig, "pairs_per_view", 1)]


@pytest.mark.parametrize(("cls", "name", "low"), FIELDS)
def test_integer_fields_refuse_fractions_booleans_and_small_values(cls, name, low):
    assert getattr(cls(**{name: 3}), name) == 3
    bad = [2.5, True, "3"] + ([low - 1] if low is not None else [])
    for value in bad:
        with pytest.raises(InvalidConfigError, match=f"{cls.__name__}.{name} = "):
            cls(**{name: value})
