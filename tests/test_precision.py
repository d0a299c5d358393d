"""precision="auto": bfloat16 only where the hardware computes it natively (hecrl_agents.precision)."""

import numpy as np
import pytest
import torch

from hecrl_agents.encoders.base import resolve_precision as encoder_precision
from hecrl_agents.iql import GCIQL, IQLConfig
from hecrl_agents.normalizer import ObsNormalizer
from hecrl_agents.precision import native_bfloat16, resolve_precision


def test_explicit_precisions_pass_through_and_bad_ones_are_refused():
    assert resolve_precision("float32", "cpu") == "float32"
    assert resolve_precision("bfloat16", "cpu") == "bfloat16"
    with pytest.raises(ValueError, match="precision='fp16'"):
        resolve_precision("fp16", "cpu")


def test_auto_follows_the_cpu_and_the_agents_use_it():
    native = native_bfloat16("cpu")
    assert resolve_precision("auto", "cpu") == ("bfloat16" if native else "float32")
    assert encoder_precision("auto", "cpu") == ("bf16" if native else "fp32")
    caps = torch.cpu.get_capabilities() if hasattr(torch.cpu, "get_capabilities") else None
    if caps is not None:  # AVX-512 alone is not native bfloat16
        assert native == bool(caps.get("amx_tile") or caps.get("avx512_bf16"))
    normalizer = ObsNormalizer(np.zeros(4, np.float32), np.ones(4, np.float32))
    agent = GCIQL((4,), 2, normalizer, IQLConfig(hidden_dim=8, num_layers=1))
    assert agent.config.precision == "auto"
    with agent.autocast():
        assert torch.is_autocast_enabled("cpu") == native
    forced = GCIQL((4,), 2, normalizer, IQLConfig(hidden_dim=8, num_layers=1, precision="bfloat16"))
    with forced.autocast():
        assert torch.is_autocast_enabled("cpu")
