"""idf.overrides: dataclass configs from "name=value,..." text (EngineConfig's cases are in
tests/test_kernels.py)."""

import pytest

from idf.control.mppi import MppiConfig
from idf.errors import ConfigError
from idf.overrides import parse_fields, replace_from_text


def test_fields_convert_by_their_annotations():
    kw = parse_fields(MppiConfig, " fixed_samples=1, init_std=0.25 ,particles=64,shift=zero")
    assert kw == {"fixed_samples": True, "init_std": 0.25, "particles": 64, "shift": "zero"}
    assert type(kw["init_std"]) is float and type(kw["particles"]) is int
    cfg = replace_from_text(MppiConfig(horizon=12), "fixed_samples=false,init_std=2")
    assert (cfg.horizon, cfg.fixed_samples, cfg.init_std) == (12, False, 2.0)
    assert parse_fields(MppiConfig, "") == {}


@pytest.mark.parametrize("text,match", [
    ("nope=1", "expected name=value"), ("particles", "expected name=value"),
    ("particles=1.5", "an integer"), ("init_std=fast", "a number"), ("fixed_samples=maybe", "true or false"),
    ("cost=1", "cannot be set from text"), ("init_std=9", "min ≤ init ≤ max"),  # the dataclass's own check
])
def test_bad_overrides_are_refused(text, match):
    with pytest.raises(ConfigError, match=match):
        replace_from_text(MppiConfig(), text, "--mppi")
