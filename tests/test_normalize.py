import pytest
import torch

from hgac.normalize import partial_frame, reference_frame


def test_partial_frame_is_the_centroid_and_max_radius_and_inverts():
    torch.manual_seed(0)
    x = torch.randn(3, 100, 3, dtype=torch.float64) * 0.05 + torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64)
    f = partial_frame(x)
    assert torch.allclose(f.center[:, 0], x.mean(1))
    y = f.apply(x)
    assert torch.allclose(y.norm(dim=-1).amax(1), torch.ones(3, dtype=torch.float64))
    assert torch.allclose(f.invert(y), x)


def test_duplicates_beyond_n_valid_do_not_move_the_frame():
    torch.manual_seed(1)
    distinct = torch.randn(2, 60, 3, dtype=torch.float64)
    padded = torch.cat([distinct, distinct[:, :1].expand(2, 40, 3)], dim=1)  # one point repeated 40 times
    f_valid = partial_frame(padded, torch.tensor([60, 60]))
    f_ref = partial_frame(distinct)
    assert torch.allclose(f_valid.center, f_ref.center) and torch.allclose(f_valid.scale, f_ref.scale)
    assert not torch.allclose(partial_frame(padded).center, f_ref.center)
    with pytest.raises(ValueError, match="n_valid"):
        partial_frame(padded, torch.tensor([0, 60]))
    with pytest.raises(ValueError, match="n_valid"):
        partial_frame(padded, torch.tensor([101, 60]))


def test_reference_frame_puts_the_complete_cloud_in_the_unit_ball_and_rejects_bad_input():
    x = torch.rand(1, 50, 3) * 3 + 5
    y = reference_frame(x).apply(x)
    assert torch.allclose(y.mean(1), torch.zeros(1, 3), atol=1e-5)
    assert float(y.norm(dim=-1).max()) == pytest.approx(1.0, rel=1e-5)
    with pytest.raises(ValueError, match="NaN"):
        reference_frame(torch.full((1, 4, 3), float("nan")))
    with pytest.raises(ValueError, match=r"\[B, N, 3\]"):
        partial_frame(torch.zeros(4, 3))


def test_a_cloud_without_extent_is_refused_instead_of_mis_scaled():
    from hgac.normalize import MIN_EXTENT, partial_frame, reference_frame

    g = torch.Generator().manual_seed(0)
    cloud = torch.randn(3, 50, 3, generator=g) * 0.05 + 0.4
    cloud[1] = cloud[1, :1] + torch.randn(50, 3, generator=g) * 1e-9  # a 1 nm blob
    with pytest.raises(ValueError, match=r"partial cloud\(s\) \[1\] span less than 1e-06"):
        partial_frame(cloud)
    with pytest.raises(ValueError, match=r"complete cloud\(s\) \[1\]"):
        reference_frame(cloud)
    small = cloud[[0]] * 1e-4  # a ~10 um object: tiny, but it has a scale, and keeps it
    f = partial_frame(small)
    assert float(f.scale) > MIN_EXTENT
    assert torch.allclose(f.invert(f.apply(small)), small, rtol=0, atol=1e-9)
    assert float(f.apply(small).norm(dim=-1).amax()) == pytest.approx(1.0, abs=1e-5)
