"""Renderer: pixel conventions and depth against analytic ray casting, lighting, backgrounds."""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image
from raycast import ray_cast

from synth.cameras import Camera, CameraSampler, look_at_origin
from synth.config import ConfigError
from synth.render import (
    BackgroundSampler,
    Light,
    Lighting,
    LightingSampler,
    Renderer,
    RenderOutput,
    composite,
    over_background,
    set_gl_platform,
)

REPO = Path(__file__).resolve().parent.parent

W, H = 160, 120
# A deliberately uncentred principal point with fractional parts, and non-square pixels.
K_ODD = np.array([[150.0, 0.0, 71.3], [0.0, 152.0, 50.8], [0.0, 0.0, 1.0]])


def analytic_depth(mesh: trimesh.Trimesh, cam: Camera, pts: np.ndarray) -> np.ndarray:
    """Camera z of the first surface through each pixel centre (inf where the ray misses)."""
    rays = np.linalg.solve(cam.K, np.c_[pts, np.ones(len(pts))].T).T  # camera z = 1
    dirs = rays @ cam.T_world_cam[:3, :3].T
    return ray_cast(mesh.triangles, np.tile(cam.center, (len(pts), 1)), dirs)


def unit_box() -> trimesh.Trimesh:
    box = trimesh.creation.box([1.0, 0.8, 0.6])
    box.apply_scale(1.0 / np.linalg.norm(box.vertices, axis=1).max())
    box.visual.vertex_colors = np.array([200, 120, 60, 255], dtype=np.uint8)
    return box


def oblique_camera(K: np.ndarray = K_ODD, dist: float = 3.2) -> Camera:
    centre = dist * np.array([0.55, -0.62, 0.56]) / np.linalg.norm([0.55, -0.62, 0.56])
    return Camera(K, look_at_origin(centre, roll_rad=0.3), W, H)


def boundary(mask: np.ndarray) -> np.ndarray:
    """Pixels of ``mask`` with a 4-neighbour outside it (one pixel wide silhouette)."""
    pad = np.pad(mask, 1)
    inner = pad[:-2, 1:-1] & pad[2:, 1:-1] & pad[1:-1, :-2] & pad[1:-1, 2:]
    return mask & ~inner


@pytest.fixture(scope="module")
def renderers():
    """The default renderer and one forced onto the separate non-multisampled depth pass."""
    with Renderer(W, H) as single, Renderer(W, H, separate_depth_pass=True) as two_pass:
        yield {"single": single, "two_pass": two_pass}


@pytest.mark.parametrize("which", ["single", "two_pass"])
def test_box_depth_and_silhouette_match_analytic(renderers, which):
    mesh, cam = unit_box(), oblique_camera()
    out = renderers[which].render(mesh, "box", cam)
    v, u = np.mgrid[0:H, 0:W]
    pts = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
    z = analytic_depth(mesh, cam, pts).reshape(H, W)
    hit = np.isfinite(z)

    assert out.depth.dtype == np.float32 and out.mask.dtype == bool
    np.testing.assert_array_equal(out.mask, out.depth > 0)
    # Pixel centres covered by the rendered silhouette equal the analytic ones: a sub-pixel
    # shift of the silhouette by d px flips about d pixels per pixel of silhouette length.
    n_edge = boundary(hit).sum()
    mismatched = (out.mask != hit).sum()
    assert mismatched <= 0.01 * n_edge, f"{mismatched} of {n_edge} silhouette pixels differ"
    # The check has teeth: the same count for a principal point off by 0.1 px is far larger.
    shifted = Camera(K_ODD + np.array([[0, 0, 0.1], [0, 0, 0.1], [0, 0, 0]]), cam.T_world_cam, W, H)
    z_shift = analytic_depth(mesh, shifted, pts).reshape(H, W)
    assert (out.mask != np.isfinite(z_shift)).sum() > 0.05 * n_edge

    both = out.mask & hit
    rel = np.abs(out.depth[both] - z[both]) / z[both]
    assert np.median(rel) < 1e-6 and rel.max() < 1e-5, (np.median(rel), rel.max())


@pytest.mark.parametrize("which", ["single", "two_pass"])
def test_sphere_depth_matches_analytic(renderers, which):
    mesh = trimesh.creation.icosphere(subdivisions=3)
    rng = np.random.default_rng(0)
    cam = CameraSampler({"width": W, "height": H}).sample(rng).cam0
    out = renderers[which].render(mesh, "ico", cam)
    ys, xs = np.nonzero(out.mask | boundary(~out.mask))
    pick = rng.choice(len(xs), 1500, replace=False)
    pts = np.stack([xs[pick], ys[pick]], axis=1).astype(np.float64)
    z = analytic_depth(mesh, cam, pts)
    d = out.depth[ys[pick], xs[pick]]
    hit = np.isfinite(z)
    assert ((d > 0) != hit).sum() <= 2  # only rays grazing a silhouette within float precision
    both = hit & (d > 0)
    rel = np.abs(d[both] - z[both]) / z[both]
    assert np.median(rel) < 1e-6 and rel.max() < 1e-5, (np.median(rel), rel.max())


def test_depth_passes_agree_and_near_far_are_tight(renderers):
    mesh, cam = unit_box(), oblique_camera()
    a = renderers["single"].render(mesh, "box", cam)
    b = renderers["two_pass"].render(mesh, "box", cam)
    np.testing.assert_array_equal(a.mask, b.mask)
    np.testing.assert_allclose(a.depth, b.depth, rtol=1e-5)
    pcam = renderers["single"]._camera
    dist = np.linalg.norm(cam.center)
    assert dist - 1.01 < pcam.znear < dist - 0.99 and dist + 0.99 < pcam.zfar < dist + 1.01


@pytest.mark.parametrize("which", ["single", "two_pass"])
def test_single_sided_surface_has_depth_from_both_sides(renderers, which):
    # An open mesh (one triangle, one winding): back faces must not be culled from depth.
    tri = trimesh.Trimesh([[-0.8, -0.5, 0.0], [0.8, -0.5, 0.0], [0.0, 0.8, 0.0]], [[0, 1, 2]])
    for side in (1.0, -1.0):
        cam = Camera(K_ODD, look_at_origin(np.array([0.3, 0.2, 3.0 * side])), W, H)
        out = renderers[which].render(tri, "tri", cam)
        assert out.mask.sum() > 500, f"no depth seen from side {side}"


def textured_sphere(rng: np.random.Generator) -> trimesh.Trimesh:
    mesh = trimesh.creation.icosphere(subdivisions=3)
    v = mesh.vertices
    uv = np.stack([np.arctan2(v[:, 1], v[:, 0]) / (2 * math.pi) + 0.5, v[:, 2] * 0.5 + 0.5], 1)
    image = Image.fromarray(rng.uniform(0, 255, (8, 8, 3)).astype(np.uint8)).resize((64, 64))
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, image=image)
    return mesh


def test_rgb_texture_colours_and_visual_kinds(renderers):
    r = renderers["single"]
    rng = np.random.default_rng(0)
    cam = CameraSampler({"width": W, "height": H}).sample(rng).cam0
    out = r.render(textured_sphere(rng), "tex", cam)
    assert out.rgb.shape == (H, W, 3) and out.rgb.dtype == np.uint8
    assert (out.rgb[~out.mask] == 0).all()  # object over black
    lit = out.rgb[out.mask].astype(float)
    assert lit.mean() > 40 and lit.std(0).min() > 10  # lit, and the texture varies

    red = trimesh.creation.icosphere(subdivisions=2)
    red.visual.vertex_colors = np.array([255, 0, 0, 255], dtype=np.uint8)
    rgb = r.render(red, "red", cam).rgb[out.mask].astype(float).mean(0)
    assert rgb[0] > 3 * max(rgb[1], rgb[2], 1.0)

    faces = trimesh.creation.box([1.0, 1.0, 1.0])
    faces.apply_scale(1 / math.sqrt(0.75))
    faces.visual.face_colors = np.array([0, 0, 255, 255], dtype=np.uint8)
    f_out = r.render(faces, "faces", cam)
    assert f_out.mask.any() and f_out.rgb[f_out.mask][:, 2].mean() > 40


def test_lighting_changes_shading_not_geometry(renderers):
    r = renderers["single"]
    mesh, cam = unit_box(), oblique_camera()
    dark = Lighting(ambient=0.05, lights=[])
    bright = Lighting(
        ambient=0.3,
        lights=[
            Light("directional", [1.0, 1.0, 1.0], 4.0, [0.0, 0.0, 1.0]),
            Light("point", [1.0, 0.9, 0.8], 30.0, [0.0, 0.0, 0.5], frame="world"),
        ],
    )
    a, b = r.render(mesh, "box", cam, dark), r.render(mesh, "box", cam, bright)
    np.testing.assert_array_equal(a.depth, b.depth)
    assert b.rgb[b.mask].mean() > a.rgb[a.mask].mean() + 20

    sampler = LightingSampler()
    rng = np.random.default_rng(3)
    for _ in range(20):
        lighting = sampler.sample(rng, cam)
        assert 1 <= len(lighting.lights) <= 3
        assert lighting.ambient.shape == (3,) and (lighting.ambient <= 0.45 + 1e-9).all()
        for light in lighting.lights:
            assert light.kind in ("directional", "point") and light.color.max() == 1.0
            if light.kind == "directional":
                # Travels away from the camera, into the scene: the visible side is lit.
                assert light.vector[2] > 0.4
    again = LightingSampler().sample(np.random.default_rng(3), cam)
    first = LightingSampler().sample(np.random.default_rng(3), cam)
    np.testing.assert_array_equal(again.ambient, first.ambient)
    with pytest.raises(ConfigError):
        LightingSampler({"n_lights": 2})
    with pytest.raises(ValueError):
        Light("spot", np.ones(3), 1.0, np.zeros(3))


def test_fill_lights_and_roughness_are_drawn_only_when_asked_for(renderers):
    """Fill lights come from every side and a drawn roughness changes the highlights, not the
    geometry; at their defaults nothing is drawn, so other renders keep their draws."""
    cam = oblique_camera()
    plain, fill = LightingSampler(), LightingSampler({"fill_lights": [4, 4]})
    a, b = np.random.default_rng(5), np.random.default_rng(5)
    assert plain.sample_roughness(a) is None
    first, second = plain.sample(a, cam), fill.sample(b, cam)
    assert len(second.lights) == len(first.lights) + 4
    np.testing.assert_array_equal(first.ambient, second.ambient)  # the same draws before them
    fills = np.array([light.vector for light in second.lights[len(first.lights) :]])
    assert np.allclose(np.linalg.norm(fills, axis=1), 1.0)
    with pytest.raises(ConfigError, match="roughness"):
        LightingSampler({"roughness": [0.2, 1.5]})
    from synth.pipeline import normalise_render_conf, render_identity

    ident = render_identity(normalise_render_conf({}))["lighting"]  # as before the keys existed
    assert not {"fill_lights", "fill_intensity", "roughness"} & set(ident)
    tuned = normalise_render_conf({"lighting": {"roughness": [0.3, 0.6]}})
    assert render_identity(tuned)["lighting"]["roughness"] == [0.3, 0.6]

    r = renderers["single"]
    mesh = trimesh.creation.icosphere(subdivisions=3)
    mesh.visual.vertex_colors = np.array([128, 128, 128, 255], dtype=np.uint8)
    head_on = Lighting(ambient=0.1, lights=[Light("directional", np.ones(3), 4.0, [0, 0, 1])])
    glossy = r.render(mesh, "grey", cam, head_on, roughness=0.15)
    matte = r.render(mesh, "grey", cam, head_on, roughness=1.0)
    np.testing.assert_array_equal(glossy.depth, matte.depth)
    assert glossy.rgb[glossy.mask].max() > matte.rgb[matte.mask].max() + 20  # a highlight
    drawn_with = r._cache["grey"].node.mesh.primitives[0].material
    assert drawn_with.roughnessFactor == pytest.approx(1.0)
    r.render(mesh, "grey", cam, head_on)  # None: the mesh's own roughness again
    assert drawn_with.roughnessFactor == pytest.approx(r._cache["grey"].roughness[0])


def test_lights_reach_the_shader_in_their_order(renderers):
    # pyrender's own sets of light nodes iterate in an order of object ids, so the shader summed
    # the lights in another order on each render and a few pixels rounded differently.
    r = renderers["single"]
    colors = [[1.0, 0.1 * i, 0.0] for i in range(5)]
    lights = [
        Light("point" if i % 2 else "directional", c, 1.0, [0.1, 0.2, 1.0])
        for i, c in enumerate(colors)
    ]
    for _ in range(2):
        r.render(unit_box(), "box", oblique_camera(), Lighting(ambient=0.2, lights=lights))
        nodes = r._scene.light_nodes
        assert [n.name for n in nodes] == [f"light-{i:03d}" for i in range(5)]
        np.testing.assert_allclose([n.light.color for n in nodes], colors)


def test_mesh_cache_reuse_and_eviction():
    mesh, cam = unit_box(), oblique_camera()
    with Renderer(W, H, cache_size=2) as r:
        first = r.render(mesh, "a", cam)
        node = r._cache["a"].node
        again = r.render(mesh, "a", cam)
        assert r._cache["a"].node is node  # converted once
        np.testing.assert_array_equal(first.depth, again.depth)
        r.render(trimesh.creation.icosphere(2), "b", cam)
        r.render(trimesh.creation.icosphere(1), "c", cam)
        assert list(r._cache) == ["b", "c"]
        # The key reused for a different mesh is rebuilt rather than rendering the stale one.
        out_c = r.render(mesh, "c", cam)
        np.testing.assert_array_equal(out_c.mask, first.mask)
        with pytest.raises(ValueError, match="renderer is"):
            r.render(mesh, "a", Camera(cam.K, cam.T_world_cam, W + 1, H))


# --------------------------------------------------------------------------------------------
# Backgrounds and compositing
# --------------------------------------------------------------------------------------------


def test_background_kinds(tmp_path):
    rng = np.random.default_rng(0)
    black = BackgroundSampler().sample(rng, 30, 40)
    assert black.shape == (30, 40, 3) and black.dtype == np.uint8 and not black.any()
    assert (BackgroundSampler({"kind": "white"}).sample(rng, 30, 40) == 255).all()
    noise_sampler = BackgroundSampler({"kind": "noise"})
    noise = noise_sampler.sample(np.random.default_rng(1), 30, 40)
    assert noise.shape == (30, 40, 3) and noise.std() > 5
    np.testing.assert_array_equal(noise, noise_sampler.sample(np.random.default_rng(1), 30, 40))

    for i in range(2):
        Image.fromarray(rng.uniform(0, 255, (50 + 10 * i, 70, 3)).astype(np.uint8)).save(
            tmp_path / f"bg{i}.png"
        )
    (tmp_path / "notes.txt").write_text("not an image")
    images = BackgroundSampler({"kind": "images", "image_dir": str(tmp_path)})
    assert len(images.images) == 2
    crop = images.sample(rng, 30, 40)
    assert crop.shape == (30, 40, 3) and crop.dtype == np.uint8 and crop.std() > 5

    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="no images"):
        BackgroundSampler({"kind": "images", "image_dir": str(empty)})
    with pytest.raises(FileNotFoundError, match="does not exist"):
        BackgroundSampler({"kind": "images", "image_dir": str(tmp_path / "missing")})
    with pytest.raises(ValueError, match="image_dir"):
        BackgroundSampler({"kind": "images"})
    with pytest.raises(ValueError, match="kind"):
        BackgroundSampler({"kind": "plaid"})


def test_composite():
    rgb = np.full((4, 5, 3), 200, np.uint8)
    bg = np.full((4, 5, 3), 10, np.uint8)
    mask = np.zeros((4, 5), bool)
    mask[1:3, 1:4] = True
    out = composite(rgb, mask, bg)
    assert (out[mask] == 200).all() and (out[~mask] == 10).all()
    half = composite(rgb, np.full((4, 5), 0.5), bg)
    assert (half == 105).all()
    with pytest.raises(ValueError):
        composite(rgb, mask[:, :4], bg)


def test_an_antialiased_view_blends_into_its_background():
    """Where the colour is antialiased (EGL), rgb holds colour x coverage over black: over a
    background the silhouette blends in (no dark rim); without coverage every pixel with a
    surface (depth > 0: the object or a ground under it) is kept."""
    rgb = np.zeros((2, 3, 3), np.uint8)
    rgb[0] = 200  # fully covered
    rgb[1, 0] = 100  # half covered by a colour of 200
    coverage = np.zeros((2, 3), np.float32)
    coverage[0], coverage[1, 0] = 1.0, 0.5
    view = RenderOutput(rgb=rgb, depth=np.ones((2, 3), np.float32), mask=coverage > 0,
                        coverage=coverage)  # fmt: skip
    bg = np.full((2, 3, 3), 60, np.uint8)
    out = over_background(view, bg)
    assert (out[0] == 200).all() and (out[1, 0] == 130).all() and (out[1, 1:] == 60).all()
    surface = (coverage > 0).astype(np.float32)
    object_only = np.zeros((2, 3), bool)  # the covered pixels are ground, not object
    exact = RenderOutput(rgb=rgb, depth=surface, mask=object_only)
    assert (over_background(exact, bg) == composite(rgb, coverage > 0, bg)).all()


def test_egl_silhouettes_have_no_dark_rim():
    """A white sphere over a white background: no pixel darker than the background under EGL
    (its multisampled edge pixels are blended by coverage) or OSMesa (exact mask)."""
    code = """
        import numpy as np, trimesh
        from synth.cameras import Camera, intrinsics_from_fov, look_at_origin
        from synth.render import Lighting, Renderer, over_background
        try:
            r = Renderer(160, 120, platform="{platform}")
        except Exception as e:  # no EGL device / library
            print("NO_GL", type(e).__name__, e)
            raise SystemExit(0)
        m = trimesh.creation.icosphere(subdivisions=3)
        m.visual.vertex_colors = np.array([255, 255, 255, 255], np.uint8)
        K = intrinsics_from_fov(160, 120, 50.0)
        cam = Camera(K, look_at_origin(np.array([0.0, -3.5, 0.0])), 160, 120)
        out = r.render(m, "s", cam, Lighting(ambient=1.0, lights=[]))
        r.close()
        img = over_background(out, np.full((120, 160, 3), 255, np.uint8))
        print("COVERAGE", out.coverage is not None, "MIN", int(img.min()))
    """
    for platform in ("egl", "osmesa"):
        res = _run(code.format(platform=platform))
        assert res.returncode == 0, res.stderr
        if "NO_GL" in res.stdout:
            continue
        assert f"COVERAGE {platform == 'egl'} MIN 255" in res.stdout, (platform, res.stdout)


# --------------------------------------------------------------------------------------------
# GL platform selection (fresh interpreters: the platform is fixed on first import)
# --------------------------------------------------------------------------------------------


def _run(code: str) -> subprocess.CompletedProcess:
    env_code = "import os; os.environ.pop('PYOPENGL_PLATFORM', None)\n" + textwrap.dedent(code)
    return subprocess.run(
        [sys.executable, "-c", env_code], cwd=REPO, capture_output=True, text=True, timeout=60
    )


def test_set_gl_platform_after_import_under_another_platform():
    res = _run(
        """
        import sys
        import synth.render as render
        assert "pyrender" not in sys.modules and "OpenGL" not in sys.modules, "eager import"
        render.set_gl_platform("osmesa")
        import pyrender  # noqa: F401  (binds PyOpenGL to OSMesa)
        render.set_gl_platform("osmesa")  # same platform again: fine
        try:
            render.set_gl_platform("egl")
        except RuntimeError as e:
            assert "already initialised with the 'osmesa' platform" in str(e), e
            print("refused")
        """
    )
    assert res.returncode == 0, res.stderr
    assert "refused" in res.stdout


def test_set_gl_platform_rejects_unknown_name():
    with pytest.raises(ValueError, match="osmesa"):
        set_gl_platform("directx")


def test_egl_depth_needs_the_separate_pass():
    """Under EGL pyrender renders multisampled; depth from that buffer is not at pixel centres.

    Runs where an EGL implementation is available (Mesa's software EGL suffices), else skips.
    """
    res = _run(
        """
        from synth.render import Renderer
        try:
            Renderer(64, 48, platform="egl", self_check=False).close()
        except Exception as e:  # no EGL device / library
            print("NO_EGL", type(e).__name__, e)
            raise SystemExit(0)
        r = Renderer(160, 120, platform="egl")  # self-check passes with the default depth pass
        assert r.separate_depth_pass
        try:
            Renderer(160, 120, platform="egl", separate_depth_pass=False)
        except RuntimeError as e:
            assert "self-check failed" in str(e), e
            print("MSAA_DEPTH_CAUGHT")
        """
    )
    assert res.returncode == 0, res.stderr
    if "NO_EGL" in res.stdout:
        pytest.skip(f"EGL not available: {res.stdout.strip()}")
    assert "MSAA_DEPTH_CAUGHT" in res.stdout


def test_a_gl_platform_that_cannot_start_says_what_to_use(monkeypatch):
    """No EGL device: the error says to render with OSMesa, not a raw GL traceback."""
    from synth.render import Renderer, RendererUnavailable, gl_start_hint, set_gl_platform

    set_gl_platform("osmesa")  # before pyrender is imported
    import pyrender

    hint = gl_start_hint("egl", RuntimeError("eglInitialize failed"))
    assert "render.platform=osmesa" in hint and "eglInitialize failed" in hint
    assert "libosmesa6" in gl_start_hint("osmesa", ImportError("libOSMesa.so"))

    def no_device(*args, **kwargs):
        raise RuntimeError("no device")

    monkeypatch.setattr(pyrender, "OffscreenRenderer", no_device)
    with pytest.raises(RendererUnavailable, match="OSMesa could not start"):
        Renderer(64, 48, platform="osmesa")
