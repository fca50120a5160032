"""Backbones and actor/critic: the recurrent-state protocol, step mode == sequence mode."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.modules import set_recurrent_mode

from safe_metarl.modules.backbones import make_actor_critic, make_backbone
from safe_metarl.modules.registry import backbone_names, recurrent_state_keys

RNNS = ["gru", "lstm", "mamba2"]


def _sequence_td(B, T, obs_dim, resets):
    obs = torch.randn(B, T, obs_dim)
    is_init = torch.zeros(B, T, 1, dtype=torch.bool)
    is_init[:, 0] = True
    for b, t in resets:
        is_init[b, t] = True
    return obs, is_init


def _run_step_by_step(module, obs, is_init, state_keys, out_key, init_state=None):
    B, T, _ = obs.shape
    outs = []
    state = init_state or {}
    for t in range(T):
        td = TensorDict(
            {"observation": obs[:, t], "is_init": is_init[:, t], **state}, batch_size=[B]
        )
        td = module(td)
        outs.append(td.get(out_key))
        state = {k: td.get(("next", k)) for k in state_keys}
    return torch.stack(outs, 1)


class TestActorCritic:
    @pytest.mark.parametrize("backbone", RNNS)
    def test_step_equals_sequence_with_reset_in_middle(self, backbone):
        torch.manual_seed(0)
        actor, critic = make_actor_critic(
            3, 4, backbone, hidden_size=16, mlp_cells=(16,), backbone_kwargs=_kw(backbone)
        )
        B, T = 3, 11
        obs, is_init = _sequence_td(B, T, 3, resets=[(0, 5), (2, 7), (2, 8)])
        for module, out_key in ((critic, "state_value"), (actor.module[0], "loc")):
            skeys = recurrent_state_keys(module)
            step = _run_step_by_step(module, obs, is_init, skeys, out_key)
            zeros = {k: torch.zeros(B, T, *step_state_shape(module, k)) for k in skeys}
            seq_td = TensorDict(
                {"observation": obs, "is_init": is_init, **zeros}, batch_size=[B, T]
            )
            with set_recurrent_mode(True):
                seq = module(seq_td).get(out_key)
            assert torch.allclose(step, seq, atol=1e-5), (step - seq).abs().max()

    @pytest.mark.parametrize("backbone", RNNS)
    def test_memory_matters_and_is_init_resets(self, backbone):
        _actor, critic = make_actor_critic(
            3, 4, backbone, hidden_size=16, mlp_cells=(16,), backbone_kwargs=_kw(backbone)
        )
        obs = torch.randn(2, 6, 3)
        obs[1, :3] = obs[0, :3] + 1.0  # different history, same last three observations
        obs[1, 3:] = obs[0, 3:]
        is_init = torch.zeros(2, 6, 1, dtype=torch.bool)
        is_init[:, 0] = True
        skeys = recurrent_state_keys(critic)
        v = _run_step_by_step(critic, obs, is_init, skeys, "state_value")
        assert not torch.allclose(v[0, -1], v[1, -1])  # memory
        is_init[:, 3] = True  # a reset before the shared tail erases the difference
        v = _run_step_by_step(critic, obs, is_init, skeys, "state_value")
        assert torch.allclose(v[0, 3:], v[1, 3:], atol=1e-6)

    def test_primers_match_states(self):
        actor, _ = make_actor_critic(2, 4, "lstm", hidden_size=8, mlp_cells=(8,))
        from torchrl.modules.utils import get_primers_from_module

        primer = get_primers_from_module(actor)
        names = set(primer.primers.keys())
        assert names == {"actor_rs_h", "actor_rs_c"}

    def test_mlp_is_memoryless(self):
        _actor, critic = make_actor_critic(3, 4, "mlp", hidden_size=8, mlp_cells=(8,))
        assert recurrent_state_keys(critic) == []
        obs = torch.randn(5, 3)
        td = TensorDict({"observation": obs, "is_init": torch.zeros(5, 1, dtype=torch.bool)}, [5])
        v1 = critic(td.clone())["state_value"]
        v2 = critic(td.clone())["state_value"]
        assert torch.equal(v1, v2)

    def test_unknown_backbone_lists_choices(self):
        with pytest.raises(ValueError, match="valid choices"):
            make_backbone("transformer", 4, 4, "x", "y", "rs")
        assert set(backbone_names()) == {"gru", "lstm", "mamba2", "mlp"}

    def test_tanh_normal_actions_in_range(self):
        actor, _ = make_actor_critic(2, 4, "gru", hidden_size=8, mlp_cells=(8,))
        td = TensorDict(
            {"observation": torch.randn(64, 2), "is_init": torch.ones(64, 1, dtype=torch.bool)},
            [64],
        )
        a = actor(td)["action"]
        assert a.abs().max() <= 1.0 and a.shape == (64, 4)

    def test_bounded_scale_starts_at_init_and_never_exceeds_max(self):
        actor, _ = make_actor_critic(
            2, 3, "mlp", hidden_size=8, mlp_cells=(8,), init_scale=0.05, max_scale=0.1
        )
        td = TensorDict({"observation": torch.randn(32, 2)}, [32])
        assert torch.allclose(actor(td.clone())["scale"], torch.full((32, 3), 0.05), atol=2e-3)
        head = [m for m in actor.modules() if isinstance(m, torch.nn.Linear)][-1]
        with torch.no_grad():
            head.bias[3:] = 1e3  # whatever the network says, the std stays below the bound
        assert torch.all(actor(td.clone())["scale"] <= 0.1)
        assert torch.allclose(actor(td.clone())["scale"], torch.full((32, 3), 0.1))
        with torch.no_grad():
            head.bias[3:] = -1e3
        assert torch.allclose(actor(td.clone())["scale"], torch.full((32, 3), 1e-3))
        with pytest.raises(ValueError, match="max_scale"):
            make_actor_critic(2, 3, "mlp", hidden_size=8, init_scale=0.2, max_scale=0.1)

    @pytest.mark.parametrize("max_scale", [None, 0.5])
    def test_per_dimension_initial_scales(self, max_scale):
        want = torch.tensor([0.05, 0.1, 0.3])
        actor, _ = make_actor_critic(
            2,
            3,
            "mlp",
            hidden_size=8,
            mlp_cells=(8,),
            init_scale=want.tolist(),
            max_scale=max_scale,
        )
        td = TensorDict({"observation": torch.randn(32, 2)}, [32])
        got = actor(td)["scale"]
        assert torch.allclose(got, want.expand(32, 3), rtol=0.05)
        with pytest.raises(ValueError, match="one per action dimension"):
            make_actor_critic(2, 3, "mlp", hidden_size=8, init_scale=[0.1, 0.2])


def step_state_shape(module, key):
    for m in module.modules():
        if hasattr(m, "make_tensordict_primer"):
            spec = m.make_tensordict_primer().primers
            if key in spec.keys():
                return spec[key].shape
    raise KeyError(key)


def _kw(backbone):
    return {"d_state": 8, "headdim": 8, "chunk_size": 4} if backbone == "mamba2" else {}


@pytest.mark.parametrize(
    "task", ["cruise", "docking", "docking_adversarial", "inspection", "inspection_adversarial"]
)
def test_an_untrained_policy_starts_at_its_tasks_fixed_gains(task):
    """With `task.init_at_fixed_gains` (every packaged task) the untrained policy's
    deterministic action decodes to the fixed gains (session 18: inspection's started at
    theta_1 = 0.794 instead of 1.0, clipped at the range's edge, and failed 5 of 500 bank
    cases at the first step). The head's small weights leave a deviation of about 1 %."""
    from hydra import compose, initialize_config_module
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from safe_metarl.algos.common import make_codec, make_models, obs_dim

    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        cfg = compose(config_name="config", overrides=[f"task={task}", "backbone=mlp"])
    torch.manual_seed(0)
    actor, _ = make_models(cfg)
    td = TensorDict({"observation": torch.randn(16, obs_dim(cfg))}, [16])
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        a = actor(td)["action"]
    codec = make_codec(cfg.task)
    thetas, cv, _ = codec.decode(a)
    got = torch.cat([*thetas, *([cv[:, None]] if cv is not None else [])], -1)
    fg = cfg.task.fixed_gains
    want = torch.tensor([float(g) for row in fg.theta for g in row] + (
        [float(fg.cv)] if fg.cv is not None else []), dtype=torch.float64)  # fmt: skip
    assert torch.allclose(got, want.expand_as(got), rtol=0.05), (got[0], want)
