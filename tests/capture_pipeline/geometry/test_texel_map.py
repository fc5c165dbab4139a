"""Texel maps (capture_pipeline.geometry.texel_map): which texels an island covers, the barycentrics
that locate them, gutters that extend islands, serialisation and the store cache."""

from __future__ import annotations

import numpy as np
import pytest

from capture_pipeline.geometry.texel_map import TexelMap, build_texel_map, get_texel_map, interpolate, layout_digest
from capture_pipeline.geometry.uv import texel_centers


def _layout():
    """Two islands: a right triangle in the lower-left quarter and a square on the right."""
    uvs = np.array([[0.05, 0.05], [0.45, 0.05], [0.05, 0.45],
                    [0.6, 0.2], [0.9, 0.2], [0.9, 0.8], [0.6, 0.8]], np.float32)
    face_uvs = np.array([[0, 1, 2], [3, 4, 5], [3, 5, 6]])
    return uvs, face_uvs


def test_shapes_dtypes_and_island_membership():
    """Listed texels are sorted flat indices; a texel is 'inside' exactly when its centre
    (capture_pipeline.geometry.uv convention: row 0 at the top) lies in a UV triangle."""
    uvs, fu = _layout()
    tm = build_texel_map(uvs, fu, 64, gutter=2)
    assert tm.texel.dtype == np.int32 and tm.tri.dtype == np.int32
    assert tm.bary.shape == (tm.n, 2) and tm.bary.dtype == np.float32
    assert tm.inside.dtype == bool and tm.src.shape == (tm.n,)
    assert (np.diff(tm.texel) > 0).all()
    c = texel_centers(64, 64).reshape(-1, 2)[tm.texel[tm.inside]]
    in_tri = (c[:, 0] >= 0.05) & (c[:, 1] >= 0.05) & (c[:, 0] + c[:, 1] <= 0.5)
    in_sq = (c[:, 0] >= 0.6) & (c[:, 0] <= 0.9) & (c[:, 1] >= 0.2) & (c[:, 1] <= 0.8)
    assert (in_tri | in_sq).all()
    # count matches the analytic areas (0.08 + 0.18 of the unit square) to a border's worth
    assert abs(tm.inside.sum() - 0.26 * 64 * 64) < 0.05 * 0.26 * 64 * 64


def test_interpolating_uvs_gives_texel_centres():
    """Known answer: interpolating the UV corners with the stored barycentrics reproduces
    each inside texel's centre, and gutter texels' (extrapolated) centres too."""
    uvs, fu = _layout()
    tm = build_texel_map(uvs, fu, 128, gutter=3)
    got = interpolate(tm, uvs, fu)
    want = texel_centers(128, 128).reshape(-1, 2)[tm.texel]
    assert np.abs(got - want).max() < 1e-5


def test_gutter_band_and_sources():
    """Gutter texels lie within `gutter` texels of an island and copy from an inside texel
    of the same island (their nearest)."""
    uvs, fu = _layout()
    R, g = 64, 3
    tm = build_texel_map(uvs, fu, R, gutter=g)
    gut = ~tm.inside
    assert gut.any()
    assert tm.inside[tm.src].all() and (tm.src[tm.inside] == np.flatnonzero(tm.inside)).all()
    r, c = np.divmod(tm.texel, R)
    d = np.hypot(r[gut] - r[tm.src[gut]], c[gut] - c[tm.src[gut]])
    assert d.max() <= g + 0.5
    # the source is on the same island: same triangle group
    island = np.where(tm.tri == 0, 0, 1)
    assert (island[gut] == island[tm.src[gut]]).all()
    assert build_texel_map(uvs, fu, R, gutter=0).inside.all()


def test_owner_at_matches_the_scattered_triangle_image():
    """owner_at (binary search in the texel list) gives, at every texel of the grid,
    the triangle of an inside texel and -1 on gutter and background texels: the
    ``scatter(where(inside, tri, -1))`` image it replaces in the seam QA."""
    uvs, fu = _layout()
    R = 64
    tm = build_texel_map(uvs, fu, R, gutter=3)
    dense = tm.scatter(np.where(tm.inside, tm.tri, -1), fill=-1)
    r, c = np.divmod(np.arange(R * R), R)
    got = tm.owner_at(r, c).reshape(R, R)
    assert (got == dense).all()
    assert (got == -1).any() and (got == 0).any() and (got >= 1).any()
    empty = TexelMap(R, 0, np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros((0, 2), np.float32),
                     np.zeros(0, bool), np.zeros(0, np.int32))
    assert (empty.owner_at(r[:5], c[:5]) == -1).all()


def test_bytes_round_trip_and_digest():
    """to_bytes/from_bytes round-trips every array; the digest changes with the layout,
    the resolution and the gutter."""
    uvs, fu = _layout()
    tm = build_texel_map(uvs, fu, 32, gutter=2)
    back = TexelMap.from_bytes(tm.to_bytes())
    for k in ("texel", "tri", "bary", "inside", "src"):
        assert np.array_equal(getattr(tm, k), getattr(back, k))
    assert back.digest == tm.digest == layout_digest(uvs, fu, 32, 2)
    assert len({layout_digest(uvs, fu, 32, 2), layout_digest(uvs, fu, 64, 2),
                layout_digest(uvs, fu, 32, 3), layout_digest(uvs * 0.9, fu, 32, 2)}) == 4


def test_open_memory_maps_the_serialised_map(tmp_path):
    """TexelMap.open reads to_bytes' file without copying (numpy memmaps, read-only) and
    gives the same arrays and digest; a compressed archive is refused."""
    import zipfile

    uvs, fu = _layout()
    tm = build_texel_map(uvs, fu, 32, gutter=2)
    p = tmp_path / "map.npz"
    p.write_bytes(tm.to_bytes())
    back = TexelMap.open(str(p))
    for k in ("texel", "tri", "bary", "inside", "src"):
        a = getattr(back, k)
        assert isinstance(a, np.memmap) and not a.flags.writeable
        assert np.array_equal(getattr(tm, k), a) and a.dtype == getattr(tm, k).dtype
    assert (back.resolution, back.gutter, back.digest) == (tm.resolution, tm.gutter, tm.digest)
    q = tmp_path / "zipped.npz"
    with zipfile.ZipFile(p) as zin, zipfile.ZipFile(q, "w", zipfile.ZIP_DEFLATED) as zout:
        for n in zin.namelist():
            zout.writestr(n, zin.read(n))
    with pytest.raises(ValueError, match="is compressed"):
        TexelMap.open(str(q))


def test_store_cache_builds_once(tmp_path, monkeypatch):
    """With a stage's memo (the runner's, over a store), a map is built once, stored
    content-addressed, and read back (not rebuilt) by a fresh process memo."""
    import capture_pipeline.geometry.texel_map as tmod
    from capture_pipeline.engine.memo import StoreMemo
    from capture_pipeline.store import Store

    uvs, fu = _layout()
    st = Store(str(tmp_path / "store"))
    tmod._MEMO.clear()
    a = get_texel_map(uvs, fu, 48, 2, memo=StoreMemo(st))
    tmod._MEMO.clear()
    monkeypatch.setattr(tmod, "build_texel_map", lambda *a, **k: pytest.fail("rebuilt"))
    b = get_texel_map(uvs, fu, 48, 2, memo=StoreMemo(st))
    assert np.array_equal(a.texel, b.texel) and np.array_equal(a.bary, b.bary)
    m = StoreMemo(st).lookup(a.digest)
    assert m is not None and m.bytes() == a.to_bytes()
    tmod._MEMO.clear()


@pytest.mark.parametrize("uvs,fu,msg", [
    (np.zeros((3, 3)), np.array([[0, 1, 2]]), r"uvs must have shape \(T, 2\)"),
    (np.zeros((3, 2)), np.array([0, 1, 2]), r"face_uvs must have shape \(F, 3\)"),
])
def test_bad_shapes(uvs, fu, msg):
    """Malformed layouts raise a ValueError naming the argument."""
    with pytest.raises(ValueError, match=msg):
        build_texel_map(uvs, fu, 16)


def test_memoised_map_is_still_written_to_a_new_store(tmp_path):
    """A map already built in this process (memo) for one store is written to a second
    store on first use there: what a texture artifact references must not depend on which
    stages the process ran before (found by a fresh-clone CI run)."""
    from capture_pipeline.engine.memo import StoreMemo
    from capture_pipeline.geometry.texel_map import get_texel_map, layout_digest
    from capture_pipeline.store import Store

    uvs = np.array([[0.1, 0.1], [0.9, 0.1], [0.1, 0.9]], np.float32)
    fuv = np.array([[0, 1, 2]])
    a, b = StoreMemo(Store(str(tmp_path / "a"))), StoreMemo(Store(str(tmp_path / "b")))
    tm = get_texel_map(uvs, fuv, 64, 2, memo=a)
    assert get_texel_map(uvs, fuv, 64, 2, memo=b) is tm  # the memo answered
    key = layout_digest(uvs, fuv, 64, 2)
    assert b.lookup(key) is not None and b.lookup(key).digest == a.lookup(key).digest


def _interpolate_reference(tm, vals, faces):
    """The formula in numpy: v2 + b0 (v0 - v2) + b1 (v1 - v2) per texel, float32."""
    f = faces[tm.tri]
    b0, b1 = tm.bary[:, :1], tm.bary[:, 1:2]
    v0, v1, v2 = vals[f[:, 0]], vals[f[:, 1]], vals[f[:, 2]]
    return v2 + b0 * (v0 - v2) + b1 * (v1 - v2)


def test_interpolate_is_the_barycentric_formula_bit_for_bit():
    """The compiled interpolation equals the numpy formula exactly (same operation order, float32),
    on the ICT head's layout, and its unit-length variant normalises each row."""
    from capture_pipeline.geometry.uv import pack_udim
    from fixtures.assets import ict_head_npz

    d = np.load(ict_head_npz())
    uvs = pack_udim(d["uvs"])
    tm = build_texel_map(uvs, d["face_uvs"], 256, 2)
    vals = np.random.default_rng(2).normal(size=(len(d["vertices"]), 3)).astype(np.float32)
    out = interpolate(tm, vals, d["faces"])
    assert np.array_equal(out, _interpolate_reference(tm, vals, d["faces"]))
    unit = interpolate(tm, vals, d["faces"], normalise=True)
    np.testing.assert_allclose(unit, out / np.linalg.norm(out, axis=1, keepdims=True), atol=1e-6)
