import dataclasses

import torch

from vertiadaptor.dataset import RAW_EMBED_DIM, TrajectoryBatch, Transitions
from vertiadaptor.devices import resolve_precision
from vertiadaptor.frames import world_to_body_delta, wrap_angle
from vertiadaptor.models import VA, DeltaPredictor, OnlineAdapter, Predictor, RLSAdapter, RLSConfig, VAConfig


class _TrueDeltas(DeltaPredictor):
    """Returns the logged body-frame deltas, step by step."""

    def __init__(self, deltas):
        self.deltas, self.t = deltas, 0

    def predict_delta(self, state, control, embedding):
        d = self.deltas[:, self.t]
        self.t += 1
        return d


def test_rollout_of_true_deltas_reproduces_logged_trajectory(batch):
    pose = batch.pose.reshape(-1, batch.length + 1, 6).double()
    deltas = world_to_body_delta(pose[:, :-1], pose[:, 1:])
    pred = _TrueDeltas(deltas)
    out = pred.rollout(pose[:, 0], batch.control.reshape(-1, batch.length, 2).double(),
                       batch.embedding.reshape(-1, batch.length, RAW_EMBED_DIM).double())
    assert out.shape == pose.shape
    err = out - pose
    err[..., 5] = wrap_angle(err[..., 5])
    assert err.abs().max() < 1e-9


def test_adapted_predictor_interface(small_model, batch):
    ex = batch.transitions()
    flat = Transitions(*(t.reshape(-1, t.shape[-1]) for t in (ex.pose, ex.control, ex.embedding, ex.next_pose)))
    p = small_model.adapt(flat)
    assert isinstance(p, Predictor) and p.alpha.shape == (4,)
    B, T = 5, 7
    x0 = batch.pose[0, :B, 0]
    u, e = batch.control[0, :B, :T], batch.embedding[0, :B, :T]
    with torch.no_grad():
        traj = p.rollout(x0, u, e)
        assert traj.shape == (B, T + 1, 6)
        torch.testing.assert_close(traj[:, 0], x0)
        torch.testing.assert_close(traj[:, 1], p.predict(x0, u[:, 0], e[:, 0]))
        # per-world coefficients broadcast over each world's batch
        pw = small_model.adapt(ex)
        assert pw.alpha.shape == (3, 4)
        out = pw.rollout(batch.pose[:, :, 0], batch.control[:, :, :T], batch.embedding[:, :, :T])
        assert out.shape == (3, 6, T + 1, 6)
        torch.testing.assert_close(out[1], small_model.adapt(Transitions(
            ex.pose[1], ex.control[1], ex.embedding[1], ex.next_pose[1])).rollout(
            batch.pose[1, :, 0], batch.control[1, :, :T], batch.embedding[1, :, :T]), atol=1e-5, rtol=1e-5)
        # bf16 autocast stays close to fp32
        d32 = p.predict_delta(x0, u[:, 0], e[:, 0])
        d16 = p.with_precision("bf16").predict_delta(x0, u[:, 0], e[:, 0])
        assert d16.dtype == torch.float32
        assert (d16 - d32).abs().max() < 0.05 * d32.abs().max() + 1e-3
        # its own precision wins over a caller's autocast; without one (None) the caller's is in effect
        with torch.autocast("cpu", dtype=torch.bfloat16):
            assert torch.equal(p.with_precision("fp32").predict_delta(x0, u[:, 0], e[:, 0]), d32)
            assert torch.equal(p.predict_delta(x0, u[:, 0], e[:, 0]), d16)


def test_modality_switches_drop_inputs(stats, batch):
    pose, u = batch.pose[0, :4, 0], batch.control[0, :4, 0]
    e = batch.embedding[0, :4, 0]
    e2 = e.clone()
    e2[:, :64] += 1.0  # change elevation only
    e3 = e.clone()
    e3[:, 64:] += 1.0  # change semantics only
    for use_e, use_s in [(False, True), (True, False), (False, False), (True, True)]:
        m = VA(VAConfig(k=2, hidden=8, embed_hidden=8, use_elevation=use_e, use_semantic=use_s), stats)
        with torch.no_grad():
            g, g2, g3 = (m.basis_increments(pose, u, x) for x in (e, e2, e3))
        assert torch.equal(g, g2) == (not use_e)
        assert torch.equal(g, g3) == (not use_s)


def test_online_adapter_windows_and_period(small_model, batch):
    ex = batch.transitions()
    pose, u, e, nxt = (t[0] for t in (ex.pose, ex.control, ex.embedding, ex.next_pose))
    oa = OnlineAdapter(small_model, window=8, period=5, min_samples=3)
    torch.testing.assert_close(oa.predictor.alpha, small_model.alpha_prior)
    flags = [oa.observe(pose[i], u[i], e[i], nxt[i]) for i in range(20)]
    assert [i for i, f in enumerate(flags) if f] == [2, 7, 12, 17]
    expect = small_model.adapt(Transitions(pose[10:18], u[10:18], e[10:18], nxt[10:18])).alpha
    torch.testing.assert_close(oa.predictor.alpha, expect)
    bad = e[0].clone()
    bad[0] = float("nan")
    assert not oa.observe(pose[0], u[0], bad, nxt[0]) and oa.skipped == 1


def test_sampler_contract(splits):
    train, val = splits
    assert set(train.world_ids).isdisjoint(val.world_ids)
    b1 = train.sample(4, 3, 9, torch.Generator().manual_seed(1))
    b2 = train.sample(4, 3, 9, torch.Generator().manual_seed(1))
    assert isinstance(b1, TrajectoryBatch)
    assert b1.pose.shape == (4, 3, 10, 6) and b1.control.shape == (4, 3, 9, 2)
    assert b1.embedding.shape == (4, 3, 9, 128) and b1.pose.dtype == torch.float32
    assert len(set(b1.world_ids.tolist())) == 4
    assert torch.equal(b1.pose, b2.pose) and torch.equal(b1.embedding, b2.embedding)
    assert (b1.pose[..., 5].abs() <= torch.pi + 1e-6).all()
    assert ((b1.control[..., 0].abs() <= 1) & (b1.control[..., 1] >= 0) & (b1.control[..., 1] <= 3.0001)).all()


def test_prior_is_the_least_squares_fit_on_pooled_training_transitions(small_model, splits):
    """Oracle: the ridge normal equations written out in float64 with numpy on the same pooled samples."""
    import numpy as np

    alpha = small_model.fit_prior(splits[0], torch.Generator().manual_seed(4), 2, 3, 4, 6).clone()
    pools = [splits[0].sample(3, 4, 6, g).transitions() for g in [torch.Generator().manual_seed(4)] for _ in range(2)]
    ex = Transitions(*(torch.cat([getattr(t, f).reshape(-1, getattr(t, f).shape[-1]) for t in pools])
                       for f in ("pose", "control", "embedding", "next_pose")))
    with torch.no_grad():
        G = small_model.basis_increments(ex.pose, ex.control, ex.embedding).double().numpy()  # (M, k, 6)
        y = small_model.conditioning.normalized_targets(ex.pose, ex.next_pose).double().numpy()  # (M, 6)
    M, k = G.shape[:2]
    A = np.einsum("mid,mjd->ij", G, G) / M + small_model.config.ridge * np.eye(k)
    want = np.linalg.solve(A, np.einsum("mid,md->i", G, y) / M)
    np.testing.assert_allclose(alpha.double().numpy(), want, rtol=1e-4, atol=1e-6)
    assert torch.equal(small_model.prior().alpha, alpha)


def test_adapting_in_bf16_reaches_the_fp32_optimum_within_bf16_rounding(small_model, batch):
    """``adaptation.precision = "bf16"``: the bases' products over the buffer in bf16, the sums and the solve in
    float64. Its coefficients, scored by the fp32 least-squares objective they are meant to minimise, lose at
    most 1 % to the fp32 solve (that objective's exact optimum); it really ran in bf16 (other digits), fp32 is the
    default, auto is whichever of the two the CPU resolves it to (the same computation, so bit for bit), and the
    adapted predictor evaluates in fp32 unless told otherwise."""
    ex = batch.transitions()
    flat = Transitions(*(t.reshape(-1, t.shape[-1]) for t in (ex.pose, ex.control, ex.embedding, ex.next_pose)))
    in_precision = {p: small_model.with_adaptation(dataclasses.replace(small_model.config.adaptation, precision=p))
                    for p in ("fp32", "bf16", "auto")}
    alpha = {p: m.adapt(flat).alpha for p, m in in_precision.items()}
    ridge = small_model.config.adaptation_ridge
    with torch.no_grad():
        G, y = small_model.transition_terms(flat)  # fp32: the objective scored

    def objective(a):
        residual = torch.einsum("mkd,k->md", G.double(), a.double()) - y.double()
        return float(residual.square().sum(-1).mean() + ridge * a.double().square().sum())

    assert small_model.config.adaptation.precision == "fp32"
    assert torch.equal(alpha["fp32"], small_model.adapt(flat).alpha)
    assert not torch.equal(alpha["bf16"], alpha["fp32"])
    assert objective(alpha["fp32"]) <= objective(alpha["bf16"]) <= 1.01 * objective(alpha["fp32"])
    assert torch.equal(alpha["auto"], alpha[resolve_precision("auto", torch.device("cpu"))])
    assert in_precision["bf16"].adapt(flat).precision is None and alpha["bf16"].dtype == torch.float32


def test_rls_observes_in_the_adaptation_precision(small_model, batch, monkeypatch):
    """RLS in ``adaptation.precision`` too: started from a buffer it is the batch adaptation in that precision,
    and each observed transition's regressors are the bases' bf16 ones (the same computation as under a bf16
    autocast), not fp32's."""
    ex = batch.transitions()
    flat = Transitions(*(t.reshape(-1, t.shape[-1]) for t in (ex.pose, ex.control, ex.embedding, ex.next_pose)))
    bf16 = small_model.with_adaptation(dataclasses.replace(small_model.config.adaptation, precision="bf16"))
    online = RLSAdapter(bf16, RLSConfig(), examples=flat.slice(slice(0, 40)))
    start = bf16.adapt(flat.slice(slice(0, 40))).alpha
    torch.testing.assert_close(online.predictor.alpha.float(), start, atol=1e-5, rtol=1e-5)
    seen = []
    monkeypatch.setattr(online, "absorb", lambda G, y, valid=None: seen.append(G) or True)
    one = [t[40] for t in (flat.pose, flat.control, flat.embedding, flat.next_pose)]
    online.observe(*one)
    with torch.no_grad():
        fp32, _ = small_model.least_squares_terms(*one)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            expected, _ = small_model.least_squares_terms(*one)
    assert torch.equal(seen[0], expected) and not torch.equal(seen[0], fp32)
