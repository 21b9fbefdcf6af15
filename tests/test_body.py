import numpy as np
import pytest
import torch

from mcd.body import BODY25_NAMES, PART_NAMES, BodyParams, load_body_model, load_params
from tests.smplx_fixture import write_fake_smplx


@pytest.fixture(scope="module", params=["full", "low"])
def anny(request):
    return load_body_model("anny", request.param)


def test_outputs_are_batched_and_named(anny):
    p = anny.default_params(3)
    out = anny(p)
    V = anny.num_vertices
    assert out.vertices.shape == (3, V, 3)
    assert out.keypoints.shape == (3, 25, 3)
    assert out.joints.shape == (3, len(anny.joint_names), 3)
    assert anny.faces.max() < V
    assert anny.part_labels.shape == (V,)
    # every named part is present
    assert set(np.unique(anny.part_labels.numpy())) == set(range(len(PART_NAMES)))


def test_rest_height_adult_range(anny):
    shape = torch.tensor([[g, 0.5, 0.5, 0.5, h, 0.5] for g in (0.0, 1.0) for h in (0.4, 0.5, 0.7)])
    p = anny.default_params(len(shape)).replace(shape=shape)
    z = anny(p).vertices[..., 2]
    height = (z.max(1).values - z.min(1).values).numpy()
    assert np.all(height > 1.40) and np.all(height < 2.05), height


def test_body25_order(anny):
    kp = anny(anny.default_params(1)).keypoints[0].numpy()
    idx = {n: i for i, n in enumerate(BODY25_NAMES)}
    # rest frame: left side at +x, z up
    for part in ("shoulder", "elbow", "wrist", "hip", "knee", "ankle", "eye", "ear", "heel", "big_toe"):
        assert kp[idx[f"left_{part}"], 0] > kp[idx[f"right_{part}"], 0], part
    assert kp[idx["nose"], 2] > kp[idx["neck"], 2]
    np.testing.assert_allclose(kp[idx["mid_hip"]], 0.5 * (kp[idx["left_hip"]] + kp[idx["right_hip"]]), atol=1e-6)


def test_low_and_full_keypoints_agree():
    full, low = load_body_model("anny", "full"), load_body_model("anny", "low")
    p = full.default_params(1)
    p.pose[0, full.pose_index(["lowerleg01.L"])[0], 0] = 1.2
    d = (full(p).keypoints - low(p).keypoints).norm(dim=-1)
    assert d.max() < 0.03, d


def test_finite_difference_gradient():
    model = load_body_model("anny", "low").double()
    try:
        p = model.default_params(1)
        idx = model.pose_index(["upperleg01.L", "lowerleg01.R", "spine03"])
        sel_vertices = torch.arange(0, model.num_vertices, 97)

        def f(pose_sub, orient, transl, shape):
            pose = p.pose.clone()
            pose[0, idx] = pose_sub
            out = model(BodyParams(shape=shape, pose=pose, global_orient=orient, transl=transl))
            return out.vertices[0, sel_vertices], out.keypoints[0, :9]

        inputs = (torch.full((3, 3), 0.2, dtype=torch.float64, requires_grad=True),
                  torch.tensor([[0.1, -0.2, 0.3]], dtype=torch.float64, requires_grad=True),
                  torch.tensor([[0.5, 0.1, 2.0]], dtype=torch.float64, requires_grad=True),
                  torch.tensor([[0.4, 0.5, 0.6, 0.3, 0.55, 0.45]], dtype=torch.float64, requires_grad=True))
        assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-3)
    finally:
        model.float()


def test_params_round_trip(tmp_path, anny):
    p = anny.default_params(2)
    p.pose.normal_(0, 0.1, generator=torch.Generator().manual_seed(0))
    p.transl[:] = torch.tensor([0.1, 0.2, 3.0])
    anny.save(tmp_path / "p.npz", p)
    back = load_params(tmp_path / "p.npz")
    assert back.model_name == "anny" and back.model_version == anny.version
    for name in ("shape", "pose", "global_orient", "transl"):
        torch.testing.assert_close(getattr(back.params, name), getattr(p, name))


def test_bad_params_name_the_field(anny):
    p = anny.default_params(2)
    with pytest.raises(ValueError, match="BodyParams.transl"):
        anny(p.replace(transl=torch.zeros(2, 2)))
    with pytest.raises(ValueError, match="unknown body part"):
        anny.part_mask("tail")


def test_global_orient_and_translation_are_rigid(anny):
    p = anny.default_params(1)
    rest = anny(p).vertices[0]
    q = p.replace(global_orient=torch.tensor([[0.0, 0.0, np.pi / 2]]), transl=torch.tensor([[1.0, 2.0, 3.0]]))
    moved = anny(q).vertices[0]
    expect = rest @ torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]).T + torch.tensor([1.0, 2.0, 3.0])
    torch.testing.assert_close(moved, expect, atol=1e-5, rtol=0)


def test_smplx_path_on_generated_file(tmp_path):
    write_fake_smplx(tmp_path)
    model = load_body_model("smplx", model_path=tmp_path)
    p = model.default_params(2)
    p.pose.requires_grad_(True)
    out = model(p)
    assert out.vertices.shape == (2, model.num_vertices, 3)
    assert out.keypoints.shape == (2, 25, 3)
    assert out.main_joints.shape[1] == 20
    out.keypoints.sum().backward()
    assert torch.isfinite(p.pose.grad).all()
    kp = out.keypoints[0].detach().numpy()
    idx = {n: i for i, n in enumerate(BODY25_NAMES)}
    # the fixture's layout: left side at +x, y up
    assert kp[idx["left_shoulder"], 0] > kp[idx["right_shoulder"], 0]
    assert kp[idx["neck"], 1] > kp[idx["mid_hip"], 1]
    model.save(tmp_path / "s.npz", p.detach())
    assert load_params(tmp_path / "s.npz").model_name == "smplx"
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_body_model("smplx", model_path=tmp_path / "missing")


def test_transform_params_matches_transforming_vertices(tmp_path):
    import roma

    for model in (load_body_model("anny", "low"),
                  load_body_model("smplx", model_path=write_fake_smplx(tmp_path))):
        from mcd.body import transform_params

        p = model.default_params(2)
        p.pose.normal_(0, 0.2, generator=torch.Generator().manual_seed(1))
        p.global_orient[:] = torch.tensor([0.3, -0.5, 0.2])
        p.transl[:] = torch.tensor([0.2, -0.1, 1.5])
        A = roma.rotvec_to_rotmat(torch.tensor([0.4, 0.1, -1.0]))
        b = torch.tensor([1.0, -2.0, 0.5])
        expect = model(p).vertices @ A.T + b
        got = model(transform_params(model, p, A, b)).vertices
        torch.testing.assert_close(got, expect, atol=1e-4, rtol=0)


def test_transfer_vertex_labels_between_resolutions():
    from mcd.body.transfer import transfer_vertex_labels

    full, low = load_body_model("anny", "full"), load_body_model("anny", "low")
    # part labels are geometric: moving them across resolutions must mostly agree with the target's own
    moved = transfer_vertex_labels(full.part_labels.numpy(), full, low)
    assert moved.shape == (low.num_vertices,)
    assert (moved == low.part_labels.numpy()).mean() > 0.9
    with pytest.raises(ValueError, match="last dimension"):
        transfer_vertex_labels(np.zeros(5), full, low)


def test_one_row_rest_skeleton_broadcasts_bitwise():
    """A one-row rest skeleton broadcast by Anny's kinematics gives the bone transforms and poses of
    the skeleton expanded to the batch bit for bit (AnnyBody passes one row when it needs no gradient)."""
    import roma
    from anny.utils.kinematics import forward_kinematic

    model = load_body_model("anny", "low")
    a = model.anny
    gen = torch.Generator().manual_seed(5)
    B, J = 6, len(model.joint_names)
    rest = model._rest_of(torch.rand(1, model.shape_dim, generator=gen))["rest_bone_poses"]
    deltas = torch.eye(4).repeat(B, J, 1, 1)
    deltas[:, 1:, :3, :3] = roma.rotvec_to_rotmat(0.3 * torch.randn(B, J - 1, 3, generator=gen))
    ref = a.get_bone_transforms(deltas, rest.expand(B, -1, -1, -1), pose_parameterization="local-ref")
    got = forward_kinematic((a.kinematic_chain_levels, a.kinematic_chain_indices), rest, deltas, "local-ref",
                            a.reference_bone_orientations)
    for g, r in zip(got, ref):
        assert g.shape == r.shape and torch.equal(g, r)


def test_rest_geometry_shared_across_rows_matches_per_row():
    """Rows that share a shape reuse one rest geometry: outputs and gradients equal a per-row forward."""
    model = load_body_model("anny", "low").double()
    try:
        B = 7
        gen = torch.Generator().manual_seed(2)
        p = model.default_params(B)
        p.pose.normal_(0, 0.3, generator=gen)
        p.global_orient.normal_(0, 0.5, generator=gen)
        base = torch.rand(3, model.shape_dim, generator=gen, dtype=torch.float64)
        mixed = base[torch.tensor([0, 1, 0, 2, 1, 0, 0])]
        w = torch.randn(B, model.num_vertices, 3, generator=gen, dtype=torch.float64)

        def run(shape_of, leaf: torch.Tensor, rows=None):
            """Vertices and the gradients (pose, shape leaf) of sum(w * vertices) over ``rows`` (None: batched)."""
            leaf = leaf.detach().clone().requires_grad_(leaf.requires_grad)
            pose = p.pose.clone().requires_grad_(True)
            params = p.replace(pose=pose, shape=shape_of(leaf))
            if rows is None:
                v = model(params).vertices
            else:
                v = torch.cat([model(params.index([b])).vertices for b in rows])
            (w * v).sum().backward()
            return v.detach(), pose.grad, leaf.grad

        cases = {
            "one tensor expanded, shape gradient": (lambda s: s.expand(B, -1), base[:1].clone().requires_grad_(True)),
            "equal values, no shape gradient": (lambda s: s, base[:1].repeat(B, 1)),
            "mixed values, no shape gradient": (lambda s: s, mixed.clone()),
            "equal values, a gradient per row": (lambda s: s, base[:1].repeat(B, 1).requires_grad_(True)),
        }
        for name, (shape_of, leaf) in cases.items():
            got, ref = run(shape_of, leaf), run(shape_of, leaf, rows=range(B))
            assert (got[2] is None) == (not leaf.requires_grad)
            for g, r in zip(got, ref):
                if r is not None:
                    torch.testing.assert_close(g, r, rtol=0, atol=1e-12, msg=lambda m: f"{name}: {m}")
        with torch.no_grad():
            plain = model(p.replace(shape=mixed)).vertices
            with model.fixed_shape(base[:1]):
                held = model(p.replace(shape=base[:1].expand(B, -1))).vertices
                other = model(p.replace(shape=mixed)).vertices  # other shapes: computed as usual
        torch.testing.assert_close(held, model(p.replace(shape=base[:1].repeat(B, 1))).vertices, rtol=0, atol=1e-12)
        torch.testing.assert_close(other, plain, rtol=0, atol=0)
        assert model._held_rest is None  # the cache ends with the block
    finally:
        model.float()
