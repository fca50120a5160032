"""The relative degrees and the input-aware hierarchy (N = r_j), with the smooth infimum.

The smooth infimum itself is tested with the input sets (`tests/maths/test_sets.py`)."""

import pytest
import torch

from safe_metarl.safety.iccbf import iccbf_hierarchy
from safe_metarl.safety.margin import TimeSampledMargin
from safe_metarl.systems.cruise import CruiseControl
from safe_metarl.systems.docking import Docking
from safe_metarl.systems.inspection import Inspection, InspectionAdversarial

F64 = torch.float64
SYSTEMS = [CruiseControl, Docking, Inspection, InspectionAdversarial]


def _states(sys, B, seed):
    """Random states around the scenario's typical region (float64)."""
    g = torch.Generator().manual_seed(seed)
    if isinstance(sys, Docking):
        x = torch.tensor([60.0, 0.0, -0.5, 0.0, 0.1], dtype=F64)
        return x + torch.randn(B, 5, generator=g, dtype=F64) * torch.tensor(
            [20.0, 3.0, 0.3, 0.3, 0.05], dtype=F64
        )
    if isinstance(sys, Inspection):
        x = torch.randn(B, 7, generator=g, dtype=F64)
        pos = x[:, :3] / x[:, :3].norm(dim=-1, keepdim=True) * 60.0
        return torch.cat([pos, 0.1 * x[:, 3:6], x[:, 6:7]], -1)
    return torch.tensor([100.0, 20.0], dtype=F64) + torch.randn(B, 2, generator=g, dtype=F64)


class TestRelativeDegrees:
    @pytest.mark.parametrize("cls", SYSTEMS)
    def test_declared_degrees_are_the_structure(self, cls):
        """``L_g b_i`` vanishes below ``r_j - 1`` and not at ``r_j - 1`` (random states)."""
        sys = cls()
        B = 64
        x = _states(sys, B, 2)
        p = sys.nominal_params(B)
        rd = sys.barrier_relative_degrees()
        for j, r in enumerate(rd):
            # N = r - 1: L_g b_N is the first non-vanishing input gain
            thetas = [torch.full((B, max(r - 1, 0)), 0.5, dtype=F64) for _ in rd]
            res = iccbf_hierarchy(sys, x, p, thetas)
            first = res.Lg_bN[:, j].abs().amax(-1)
            assert (first > 0).float().mean() > 0.9, f"{sys.name}/{j}: L_g b_{r - 1} vanishes"
            if r >= 2:
                thetas = [torch.full((B, r - 2), 0.5, dtype=F64) for _ in rd]
                res = iccbf_hierarchy(sys, x, p, thetas)
                assert torch.equal(res.Lg_bN[:, j], torch.zeros_like(res.Lg_bN[:, j]))

    def test_bad_declaration_is_refused(self):
        sys = Docking()
        sys.relative_degrees = (2, 2)
        with pytest.raises(ValueError, match="one int >= 1 per barrier"):
            sys.barrier_relative_degrees()


class TestInputAwareHierarchy:
    @pytest.mark.parametrize("cls", [Docking, Inspection])
    def test_input_bound_enters_at_N_equal_relative_degree(self, cls):
        """At N = r the hierarchy depends on u_max (an ICCBF); at N = r - 1 it does not."""
        sys = cls()
        B = 32
        x = _states(sys, B, 3)
        p = sys.nominal_params(B)
        p_small = dict(p, u_max=p["u_max"] * 0.01)
        for N, depends in ((1, False), (2, True)):
            th = [torch.full((B, N), 0.3, dtype=F64) for _ in range(sys.n_barriers)]
            a = iccbf_hierarchy(sys, x, p, th, eps=[1e-9] * sys.n_barriers).b_N
            b = iccbf_hierarchy(sys, x, p_small, th, eps=[1e-9] * sys.n_barriers).b_N
            assert bool((a != b).any()) is depends

    @pytest.mark.parametrize("cls", [Docking, Inspection])
    def test_margin_hierarchy_equals_autograd_with_its_eps(self, cls):
        """The QP row from the margin's DA constants equals the autograd row at the same eps."""
        sys = cls()
        B = 16
        x = _states(sys, B, 4)
        p = sys.nominal_params(B)
        th = [torch.full((B, 2), 0.3, dtype=F64) for _ in range(sys.n_barriers)]
        thN = torch.full((B, sys.n_barriers), 0.3, dtype=F64)
        dt = 0.1 if cls is Docking else 1.0
        res = TimeSampledMargin(sys, orders=2, smoothing=1e-9)(x, p, th, thN, dt)
        assert res.ok.all()
        eps = [lv for lv in res.smoothing]  # per barrier, per level with an infimum
        ref = iccbf_hierarchy(sys, x, p, th, eps=eps)
        h = res.hierarchy
        assert torch.allclose(h.b_N, ref.b_N, rtol=1e-10, atol=1e-14)
        assert torch.allclose(h.Lf_bN, ref.Lf_bN, rtol=1e-9, atol=1e-14)
        assert torch.allclose(h.Lg_bN, ref.Lg_bN, rtol=1e-9, atol=1e-16)
        # eps is at least the floor, and larger where L_g b_1 nearly vanishes over the box
        for lv in res.smoothing:
            assert all((e >= 1e-9).all() for e in lv)
