"""The backbone registry: state keys, options and onboard steps come from one entry."""

import doctest
from dataclasses import replace

import pytest
import torch
from tensordict import TensorDict
from torchrl.modules import GRUModule

from safe_metarl.modules import registry
from safe_metarl.modules.backbones import make_actor_critic, make_backbone
from safe_metarl.modules.onboard import OnboardPolicy
from safe_metarl.modules.registry import (
    backbone_names,
    backbone_of,
    get_backbone,
    recurrent_state_keys,
    register_backbone,
)


class TestBackboneRegistry:
    def test_names(self):
        assert backbone_names() == ["gru", "lstm", "mamba2", "mlp"]

    @pytest.mark.parametrize("name", backbone_names())
    def test_declared_state_keys_are_what_the_module_writes_and_primes(self, name):
        spec = get_backbone(name)
        kw = {"d_state": 4, "headdim": 8, "chunk_size": 8} if name == "mamba2" else {}
        m = make_backbone(name, 3, 16, "embed", "feat", "rs", **kw)
        assert recurrent_state_keys(m) == spec.state_keys("rs")
        assert backbone_of(m) is spec
        if spec.state_names:
            assert sorted(m.make_tensordict_primer().primers.keys()) == sorted(
                spec.state_keys("rs")
            )

    def test_options_are_the_schema_of_backbone_kwargs(self):
        assert get_backbone("gru").options() == {"recurrent_backend": str}
        assert {"d_state", "headdim", "expand", "d_conv", "chunk_size"} <= set(
            get_backbone("mamba2").options()
        )
        assert get_backbone("mlp").options() == {}

    def test_unknown_name_and_option_name_the_choices(self):
        with pytest.raises(ValueError, match=r"unknown backbone 'rnn'; valid choices: \['gru'"):
            get_backbone("rnn")
        with pytest.raises(ValueError, match="no option 'd_state'; valid choices"):
            make_backbone("gru", 3, 8, "e", "f", "rs", d_state=4)

    def test_a_name_cannot_be_taken_twice(self):
        with pytest.raises(ValueError, match="'gru' is already registered"):
            register_backbone(replace(get_backbone("gru"), state_names=("x",)))

    def test_a_registered_backbone_serves_actor_critic_and_onboard(self, monkeypatch):
        class WideGRU(GRUModule):  # a new backbone: one class and one registry entry
            pass

        gru = get_backbone("gru")

        def make(input_size, hidden_size, in_key, out_key, state_keys, num_layers, **options):
            return WideGRU(
                input_size=input_size,
                hidden_size=hidden_size,
                num_layers=num_layers,
                in_keys=[in_key, *state_keys, "is_init"],
                out_keys=[out_key, *[("next", k) for k in state_keys]],
            )

        monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))  # test-local
        register_backbone(replace(gru, name="widegru", make=make, module_type=WideGRU))
        assert "widegru" in backbone_names()
        actor, critic = make_actor_critic(3, 2, "widegru", hidden_size=8, mlp_cells=(8,))
        assert isinstance(actor.module[0][1], WideGRU)
        assert recurrent_state_keys(critic) == ["critic_rs_h"]
        policy = OnboardPolicy(actor)
        assert policy.kind == "widegru"
        # the onboard step equals the TensorDict actor's deterministic action
        obs = torch.randn(2, 3)
        td = TensorDict(
            {
                "observation": obs,
                "is_init": torch.ones(2, 1, dtype=torch.bool),
                "actor_rs_h": torch.zeros(2, 1, 8),
            },
            [2],
        )
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        with set_exploration_type(ExplorationType.DETERMINISTIC):
            want = actor(td)["action"]
        got, _ = policy(obs, policy.initial_state(2), torch.ones(2, dtype=torch.bool))
        torch.testing.assert_close(got, want, rtol=0, atol=1e-6)

    def test_docstring_examples(self):
        result = doctest.testmod(registry, optionflags=doctest.NORMALIZE_WHITESPACE)
        assert result.attempted > 0 and result.failed == 0
