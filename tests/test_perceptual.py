"""ID-MRF, LPIPS and FID plumbing (egoavatar.perceptual) with locally made weight files."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from perceptual_nets import L1Distance, TinyFeatures, save_torchscript

from egoavatar.errors import ArtifactError, NotFoundError
from egoavatar.perceptual import (
    IDMRFLoss,
    VGG19Features,
    fid,
    frechet_distance,
    id_mrf,
    inception_features,
    load_network,
    lpips_distance,
)


def test_id_mrf_prefers_a_one_to_one_match_over_a_collapsed_one():
    torch.manual_seed(0)
    target = torch.randn(1, 16, 6, 6)
    shuffled = target.flatten(2)[:, :, torch.randperm(36)].reshape(1, 16, 6, 6)
    collapsed = target[:, :, :1, :1].expand(1, 16, 6, 6)  # every rendered feature is the same target feature
    noise = torch.randn(1, 16, 6, 6)
    same, perm, coll, rand = (float(id_mrf(x, target)) for x in (target, shuffled, collapsed, noise))
    assert same == pytest.approx(perm, abs=1e-5)  # a set-to-set measure: the arrangement does not matter
    assert same < coll and same < rand, (same, coll, rand)  # diversity of matches is what it rewards


def test_id_mrf_gradient_moves_features_towards_the_target():
    torch.manual_seed(1)
    target = torch.randn(1, 8, 4, 4)
    x = torch.randn(1, 8, 4, 4, requires_grad=True)
    opt = torch.optim.Adam([x], lr=0.05)
    first = float(id_mrf(x, target))
    for _ in range(100):
        opt.zero_grad()
        id_mrf(x, target).backward()
        opt.step()
    assert float(id_mrf(x, target)) < 0.5 * first


def test_vgg19_loads_a_torchvision_layout_state_dict(tmp_path):
    torch.manual_seed(2)
    ref = VGG19Features()
    for p in ref.parameters():
        p.data.normal_(0, 0.05)
    state = {f"features.{k}": v for k, v in ref.features.state_dict().items()}
    state["classifier.0.weight"] = torch.zeros(4, 4)  # torchvision's file has the classifier too: ignored
    torch.save(state, tmp_path / "vgg19.pth")
    net = VGG19Features.from_file(tmp_path / "vgg19.pth")
    x = torch.rand(1, 3, 32, 32)
    a, b = ref(x), net(x)
    assert set(a) == {"relu3_2", "relu4_2"} and a["relu3_2"].shape == (1, 256, 8, 8) and a["relu4_2"].shape == (1, 512, 4, 4)
    for k in a:
        torch.testing.assert_close(a[k], b[k])
    loss = IDMRFLoss(net, size=32)
    img = torch.zeros(40, 40, 3)
    img[8:30, 10:28] = torch.rand(22, 18, 3)
    rendered = (img + 0.1 * torch.rand_like(img)).clamp(0, 1).requires_grad_(True)
    value = loss(rendered, img)
    value.backward()
    assert torch.isfinite(value) and rendered.grad.abs().sum() > 0
    with pytest.raises(NotFoundError):
        VGG19Features.from_file(tmp_path / "missing.pth")
    torch.save({"features.0.weight": torch.zeros(3)}, tmp_path / "bad.pth")
    with pytest.raises(ArtifactError, match="VGG19"):
        VGG19Features.from_file(tmp_path / "bad.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(ArtifactError):
        VGG19Features.from_file(tmp_path / "junk.pth")


def test_frechet_distance_of_gaussians_in_closed_form():
    mu1, mu2 = np.array([0.0, 1.0, 2.0]), np.array([1.0, 1.0, 0.0])
    s1, s2 = np.diag([1.0, 4.0, 9.0]), np.diag([4.0, 4.0, 1.0])
    # diagonal covariances: |Δμ|² + Σ (σ1 − σ2)²
    assert frechet_distance(mu1, s1, mu2, s2) == pytest.approx(5.0 + (1 + 0 + 4), abs=1e-9)
    assert frechet_distance(mu1, s1, mu1, s1) == pytest.approx(0.0, abs=1e-9)
    rng = np.random.default_rng(0)
    a = rng.normal(size=(4000, 3))
    assert fid(a, a + np.array([2.0, 0.0, 0.0])) == pytest.approx(4.0, abs=1e-6)


def test_lpips_and_fid_networks_load_and_score(tmp_path):
    torch.manual_seed(3)
    x = torch.rand(1, 3, 32, 32)  # exported for one 32² pair (a user exports with dynamic shapes)
    torch.export.save(torch.export.export(L1Distance(), (x, torch.rand_like(x))), str(tmp_path / "lpips.pt2"))
    save_torchscript(TinyFeatures(), tmp_path / "feat.pt")  # the published files' format
    feat, lp = load_network(tmp_path / "feat.pt", "FID"), load_network(tmp_path / "lpips.pt2", "LPIPS")
    rng = np.random.default_rng(1)
    imgs = [rng.random((32, 32, 3)).astype(np.float32) for _ in range(20)]
    f = inception_features(feat, imgs, batch=8)
    assert f.shape == (20, 8) and np.isfinite(f).all()
    assert lpips_distance(lp, imgs[0], imgs[0]) == 0.0
    assert lpips_distance(lp, imgs[0], imgs[1]) == pytest.approx(2 * float(np.abs(imgs[0] - imgs[1]).mean()), rel=1e-5)
    with pytest.raises(NotFoundError):
        load_network(tmp_path / "none.pt", "LPIPS")
    (tmp_path / "junk.pt").write_bytes(b"\x00\x01")
    with pytest.raises(ArtifactError, match="TorchScript LPIPS"):
        load_network(tmp_path / "junk.pt", "LPIPS")
    (tmp_path / "junk.pt2").write_bytes(b"\x00\x01")
    with pytest.raises(ArtifactError, match=r"torch\.export FID"):
        load_network(tmp_path / "junk.pt2", "FID")
