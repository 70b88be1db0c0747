"""Export for artists: parameter mappings, glTF 2.0 structure, MaterialX validation, texture set."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_export_fixtures import varied_maps

from pipeline.errors import FileFormatError, LumistageError
from pipeline.export import export_maps
from pipeline.export.conventions import (
    axis_angle,
    axis_from_angle,
    gltf_alphas,
    gltf_roughness_anisotropy,
    gltf_specular,
    linear_to_srgb,
    mtlx_alphas,
    mtlx_axis_angle,
    mtlx_rotation,
    mtlx_roughness_anisotropy,
    srgb_to_linear,
)
from pipeline.export.images import read_png

alphas = st.floats(0.006, 0.5)


@settings(max_examples=60, deadline=None)
@given(alphas, alphas)
def test_gltf_roughness_follows_the_extension_formula(a1: float, a2: float) -> None:
    a_max, a_min = max(a1, a2), min(a1, a2)
    r, s = gltf_roughness_anisotropy(np.array(a_max), np.array(a_min))
    assert 0 <= s <= 1
    assert r**2 == pytest.approx(a_min, rel=1e-9)  # glTF: alpha = roughness^2 across
    assert r**2 * (1 - s**2) + 1.0 * s**2 == pytest.approx(a_max, rel=1e-9)  # mix(r², 1, s²)
    back = gltf_alphas(r, s)
    assert back[0] == pytest.approx(a_max, rel=1e-9) and back[1] == pytest.approx(a_min, rel=1e-9)


@settings(max_examples=60, deadline=None)
@given(alphas, alphas)
def test_mtlx_roughness_follows_materialx_formula(a1: float, a2: float) -> None:
    a_max, a_min = max(a1, a2), min(a1, a2)
    r, a = mtlx_roughness_anisotropy(np.array(a_max), np.array(a_min))
    # mx_roughness_anisotropy: alpha = r², aspect = sqrt(1 - a), (alpha / aspect, alpha * aspect)
    aspect = math.sqrt(1 - min(float(a), 0.98))
    expect = (min(r**2 / aspect, 1.0), r**2 * aspect) if a > 0 else (r**2, r**2)
    got = mtlx_alphas(r, a)
    assert got[0] == pytest.approx(expect[0], rel=1e-9) and got[1] == pytest.approx(expect[1], rel=1e-9)
    if a_max / a_min <= 50:  # inside MaterialX's clamp the mapping is exact
        assert got[0] == pytest.approx(a_max, rel=1e-6) and got[1] == pytest.approx(a_min, rel=1e-6)


def _mx_rotate(v: np.ndarray, degrees: float, axis: np.ndarray) -> np.ndarray:
    """MaterialX's mx_rotate_vector3, transcribed from its GLSL/OSL implementations."""
    s, c = math.sin(math.radians(degrees)), math.cos(math.radians(degrees))
    return v * c + np.cross(v, axis) * s + axis * np.dot(axis, v) * (1 - c)


@pytest.mark.parametrize("phi", [0.0, 0.3, 1.2, 2.0, 3.0])
def test_mtlx_rotation_turns_the_tangent_onto_the_major_axis(phi: float) -> None:
    axis = np.array([math.cos(phi), math.sin(phi), 0.0])
    rot = float(mtlx_rotation(axis))
    assert 0 <= rot < 0.5
    turned = _mx_rotate(np.array([1.0, 0.0, 0.0]), 360 * rot, np.array([0.0, 0.0, 1.0]))
    assert abs(np.dot(turned, axis)) == pytest.approx(1.0, abs=1e-9)
    assert math.cos(float(mtlx_axis_angle(rot)) - phi) ** 2 == pytest.approx(1.0, abs=1e-9)


def test_axis_from_angle_inverts_axis_angle_on_tilted_normals() -> None:
    maps = varied_maps()
    phi = axis_angle(maps.tangent.astype(np.float64))
    back = axis_from_angle(phi, maps.normal.astype(np.float64))
    assert np.allclose(np.abs(np.sum(back * maps.tangent, -1)), 1.0, atol=1e-5)
    assert np.allclose(np.sum(back * maps.normal, -1), 0.0, atol=1e-6)


def test_specular_split_and_srgb() -> None:
    rho_s = np.array([[[0.2, 0.5, 0.1], [0.0, 0.0, 0.0], [0.9, 0.9, 0.9], [2.0, 1.0, 0.5]]])
    k, c = gltf_specular(rho_s)
    assert np.allclose(k[..., None] * c, rho_s)  # F0 = 0.04 k c = 0.04 rho_s
    assert np.allclose(k, [[0.5, 0.0, 0.9, 1.0]]) and np.all(k <= 1)  # F90 = k <= 1
    assert np.all(c[0, :3] <= 1) and np.allclose(c[0, 3], [2.0, 1.0, 0.5])
    x = np.linspace(0, 1, 101)
    assert np.allclose(srgb_to_linear(linear_to_srgb(x)), x, atol=1e-12)
    assert linear_to_srgb(np.array(0.5)) == pytest.approx(0.7353569830524495)


# ---- glTF ---------------------------------------------------------------------------------------

_COMPONENTS = {5126: 4, 5123: 2, 5125: 4}
_TYPES = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def _check_gltf(gltf, blob: bytes, texture_bytes) -> None:
    """Structural validation of the parts of glTF 2.0 this export uses."""
    assert gltf.asset.version == "2.0"
    assert set(gltf.extensionsUsed) == {"KHR_materials_anisotropy", "KHR_materials_specular"}
    assert not gltf.extensionsRequired  # viewers without them still show a metal-rough material
    assert len(blob) >= gltf.buffers[0].byteLength
    for view in gltf.bufferViews:
        assert view.buffer == 0 and (view.byteOffset or 0) % 4 == 0
        assert (view.byteOffset or 0) + view.byteLength <= gltf.buffers[0].byteLength
    for acc in gltf.accessors:
        view = gltf.bufferViews[acc.bufferView]
        assert acc.count * _COMPONENTS[acc.componentType] * _TYPES[acc.type] <= view.byteLength
    prim = gltf.meshes[0].primitives[0]
    attrs = prim.attributes
    for name, typ in (("POSITION", "VEC3"), ("NORMAL", "VEC3"), ("TANGENT", "VEC4"), ("TEXCOORD_0", "VEC2")):
        acc = gltf.accessors[getattr(attrs, name)]
        assert acc.type == typ and acc.componentType == 5126 and acc.count == 4

    def floats(name: str, width: int) -> np.ndarray:
        acc = gltf.accessors[getattr(attrs, name)]
        view = gltf.bufferViews[acc.bufferView]
        start = view.byteOffset or 0
        return np.frombuffer(blob[start:start + acc.count * width * 4], "<f4").reshape(acc.count, width)

    pos = floats("POSITION", 3)
    acc = gltf.accessors[attrs.POSITION]
    assert np.allclose(pos.min(0), acc.min) and np.allclose(pos.max(0), acc.max)  # required min/max
    assert np.allclose(floats("NORMAL", 3), [0, 1, 0]) and np.allclose(floats("TANGENT", 4), [1, 0, 0, 1])
    idx_acc = gltf.accessors[prim.indices]
    view = gltf.bufferViews[idx_acc.bufferView]
    idx = np.frombuffer(blob[view.byteOffset:view.byteOffset + 12], "<u2")
    tri = pos[idx.reshape(2, 3)]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(normals[:, 1] > 0)  # counter-clockwise seen from the +Y side it faces
    mat = gltf.materials[prim.material]
    assert mat.pbrMetallicRoughness.metallicFactor == 0.0
    aniso = mat.extensions["KHR_materials_anisotropy"]
    spec = mat.extensions["KHR_materials_specular"]
    assert 0 <= aniso["anisotropyStrength"] <= 1 and isinstance(aniso["anisotropyRotation"], float)
    pbr = mat.pbrMetallicRoughness
    refs = [pbr.baseColorTexture.index, pbr.metallicRoughnessTexture.index, mat.normalTexture.index,
            aniso["anisotropyTexture"]["index"], spec["specularTexture"]["index"],
            spec["specularColorTexture"]["index"]]
    for ref in refs:
        tex = gltf.textures[ref]
        assert tex.sampler == 0 and 0 <= tex.source < len(gltf.images)
        data = texture_bytes(gltf.images[tex.source])
        assert data[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("suffix", [".gltf", ".glb"])
def test_gltf_loads_with_pygltflib_and_is_well_formed(tmp_path: Path, suffix: str) -> None:
    import pygltflib

    maps = varied_maps()
    out = export_maps(maps, "gltf", tmp_path / f"sample{suffix}")
    gltf = pygltflib.GLTF2().load(str(out))
    if suffix == ".glb":
        blob = gltf.binary_blob()

        def texture_bytes(image):
            view = gltf.bufferViews[image.bufferView]
            assert image.mimeType == "image/png"
            return blob[view.byteOffset:view.byteOffset + view.byteLength]
    else:
        blob = (tmp_path / gltf.buffers[0].uri).read_bytes()
        assert len(blob) == gltf.buffers[0].byteLength

        def texture_bytes(image):
            assert (tmp_path / image.uri).exists(), image.uri
            return (tmp_path / image.uri).read_bytes()
    _check_gltf(gltf, blob, texture_bytes)
    # the quad has the sample's size in metres, lying in glTF's ground plane
    pos_acc = gltf.accessors[gltf.meshes[0].primitives[0].attributes.POSITION]
    assert np.allclose(pos_acc.min, [-0.040, 0.0, -0.030]) and np.allclose(pos_acc.max, [0.040, 0.0, 0.030])


def test_gltf_textures_encode_the_maps(tmp_path: Path) -> None:
    maps = varied_maps()
    export_maps(maps, "gltf", tmp_path / "s.gltf")
    base = read_png(tmp_path / "s_base_color.png")
    assert base.shape == (12, 16, 3)
    assert np.allclose(srgb_to_linear(base), maps.rho_d, atol=2e-4)  # sRGB-encoded, 16 bits
    mr = read_png(tmp_path / "s_metallic_roughness.png")
    assert np.allclose(mr[..., 1] ** 2, np.minimum(maps.alpha_x, maps.alpha_y), rtol=3e-3, atol=1e-5)
    assert np.all(mr[..., 2] == 0)
    normal = read_png(tmp_path / "s_normal.png") * 2 - 1
    assert np.allclose(normal, maps.normal, atol=1e-4)  # +Y = image up: OpenGL
    spec = read_png(tmp_path / "s_specular.png")
    assert spec.shape[-1] == 4
    factor = json.loads((tmp_path / "s.gltf").read_text())["materials"][0]["extensions"][
        "KHR_materials_specular"]["specularColorFactor"]
    assert factor[0] >= 1 and len(set(factor)) == 1
    assert np.allclose(spec[..., 3, None] * factor[0] * srgb_to_linear(spec[..., :3]), maps.rho_s,
                       atol=3e-4 * factor[0])


def test_gltf_passes_the_khronos_validator_when_installed(tmp_path: Path) -> None:
    """The Khronos glTF-Validator (npm gltf-validator) where LUMISTAGE_GLTF_VALIDATOR names its folder."""
    import os
    import shutil
    import subprocess

    folder = os.environ.get("LUMISTAGE_GLTF_VALIDATOR")
    if not folder or shutil.which("node") is None:
        pytest.skip("set LUMISTAGE_GLTF_VALIDATOR to a folder with node_modules/gltf-validator")
    out = export_maps(varied_maps(), "gltf", tmp_path / "v.glb")
    script = ("const v=require('gltf-validator');const fs=require('fs');"
              "v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[1])))"
              ".then(r=>{console.log(JSON.stringify(r.issues));process.exit(r.issues.numErrors?1:0)})")
    res = subprocess.run(["node", "-e", script, str(out)], cwd=folder, capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
    issues = json.loads(res.stdout)
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues


def test_glb_header_and_chunks(tmp_path: Path) -> None:
    out = export_maps(varied_maps(), "gltf", tmp_path / "s.glb")
    data = out.read_bytes()
    magic, version, length = struct.unpack_from("<III", data)
    assert (magic, version, length) == (0x46546C67, 2, len(data))
    jlen, jtype = struct.unpack_from("<II", data, 12)
    assert jtype == 0x4E4F534A and jlen % 4 == 0
    blen, btype = struct.unpack_from("<II", data, 20 + jlen)
    assert btype == 0x004E4942 and blen % 4 == 0 and 28 + jlen + blen == len(data)


# ---- MaterialX -----------------------------------------------------------------------------------

def test_mtlx_passes_materialx_validation(tmp_path: Path) -> None:
    from dataclasses import replace

    import MaterialX as mx  # noqa: N813 (the package's own idiom)

    maps = varied_maps()
    mask = np.ones(maps.shape, bool)
    mask[0, 0] = False
    out = export_maps(replace(maps, mask=mask), "mtlx", tmp_path / "sample.mtlx")
    doc = mx.createDocument()
    mx.readFromXmlFile(doc, str(out))
    stdlib = mx.createDocument()
    search = mx.getDefaultDataSearchPath()
    search.append(mx.FilePath(str(Path(mx.__file__).parent / "libraries")))
    mx.loadLibraries(mx.getDefaultDataLibraryFolders(), search, stdlib)
    assert stdlib.getNodeDefs(), "MaterialX standard libraries not found"
    doc.importLibrary(stdlib)
    valid, message = doc.validate()
    assert valid, message
    shader = doc.getNodes("standard_surface")[0] if doc.getNodes("standard_surface") else None
    assert shader is not None and shader.getNodeDef() is not None
    assert [m.getName() for m in doc.getMaterialNodes()] == ["M_sample"]
    for name in ("base_color", "specular_color", "specular_roughness", "specular_anisotropy",
                 "specular_rotation", "normal", "opacity"):
        assert shader.getInput(name).getConnectedNode() is not None, name
    for image in doc.getNodes("image"):
        file = image.getInputValue("file")
        assert (tmp_path / str(file)).exists(), file
    colour = doc.getNode("sample_base_color").getInput("file")
    assert colour.getColorSpace() == "lin_rec709"


def test_mtlx_textures_hold_the_mapped_values(tmp_path: Path) -> None:
    from pipeline.exr import read_exr

    maps = varied_maps()
    export_maps(maps, "mtlx", tmp_path / "m.mtlx")
    rough = read_exr(tmp_path / "m_roughness.exr")
    a_max, a_min = np.maximum(maps.alpha_x, maps.alpha_y), np.minimum(maps.alpha_x, maps.alpha_y)
    assert np.allclose(rough**4, a_max * a_min, rtol=1e-4)
    assert np.allclose(read_exr(tmp_path / "m_anisotropy.exr"), 1 - a_min / a_max, atol=1e-6)
    assert np.allclose(read_exr(tmp_path / "m_specular_color.exr"), maps.rho_s)


# ---- texture set and errors --------------------------------------------------------------------

def test_texture_set_manifest_states_every_convention(tmp_path: Path) -> None:
    manifest = export_maps(varied_maps(), "textures", tmp_path / "tex")
    doc = json.loads(manifest.read_text())
    assert doc["format"] == "lumistage-texture-set" and doc["version"] == 1
    assert "OpenGL" in doc["conventions"]["normal_map"]
    assert "roughness^2" in doc["conventions"]["roughness"]
    for name, entry in doc["maps"].items():
        assert entry["meaning"]
        for kind in ("exr", "png"):
            if kind in entry:
                assert (tmp_path / "tex" / entry[kind]["file"]).exists(), name
                assert entry[kind]["colour_space"] in ("linear", "sRGB", "raw")
    assert doc["maps"]["base_color"]["png"]["colour_space"] == "sRGB"
    assert doc["maps"]["normal"]["png"]["convention"] == "OpenGL (+Y up)"


def test_bad_inputs_name_the_file_and_field(tmp_path: Path) -> None:
    from pipeline.export.gltf import load_gltf_maps
    from pipeline.export.textures import load_texture_set

    maps = varied_maps()
    with pytest.raises(LumistageError, match=r"must end in \.gltf or \.glb"):
        export_maps(maps, "gltf", tmp_path / "x.obj")
    with pytest.raises(LumistageError, match=r"must end in \.mtlx"):
        export_maps(maps, "mtlx", tmp_path / "x.xml")
    with pytest.raises(LumistageError, match="unknown export format"):
        export_maps(maps, "fbx", tmp_path / "x.fbx")
    manifest = export_maps(maps, "textures", tmp_path / "tex")
    doc = json.loads(manifest.read_text())
    doc["version"] = 7
    manifest.write_text(json.dumps(doc))
    with pytest.raises(FileFormatError, match=r"textures.json: version"):
        load_texture_set(tmp_path / "tex")
    bad = tmp_path / "bad.gltf"
    bad.write_text("{not json")
    with pytest.raises(FileFormatError, match=r"bad\.gltf: JSON"):
        load_gltf_maps(bad)


def test_unmeasured_texels_are_masked_out(tmp_path: Path) -> None:
    """A mask (texels with no measurement) becomes glTF alphaMode MASK and a mask map."""
    from dataclasses import replace

    from pipeline.export.gltf import load_gltf_maps
    from pipeline.export.textures import load_texture_set

    maps = varied_maps()
    mask = np.ones(maps.shape, bool)
    mask[:3, :5] = False
    holed = replace(maps, mask=mask)
    export_maps(holed, "gltf", tmp_path / "h.gltf")
    mat = json.loads((tmp_path / "h.gltf").read_text())["materials"][0]
    assert mat["alphaMode"] == "MASK" and mat["alphaCutoff"] == 0.5
    base = read_png(tmp_path / "h_base_color.png")
    assert base.shape[-1] == 4 and np.array_equal(base[..., 3] > 0.5, mask)
    assert np.array_equal(load_gltf_maps(tmp_path / "h.gltf").mask, mask)
    export_maps(maps, "gltf", tmp_path / "full.gltf")  # no mask: opaque, RGB
    assert "alphaMode" not in json.loads((tmp_path / "full.gltf").read_text())["materials"][0]
    manifest = export_maps(holed, "textures", tmp_path / "tex")
    assert json.loads(manifest.read_text())["maps"]["mask"]["exr"]["file"] == "mask.exr"
    for source in ("exr", "png"):
        assert np.array_equal(load_texture_set(tmp_path / "tex", source).mask, mask)
    from pipeline.export.materialx import load_mtlx_maps

    export_maps(holed, "mtlx", tmp_path / "h.mtlx")
    assert 'name="opacity"' in (tmp_path / "h.mtlx").read_text()
    assert np.array_equal(load_mtlx_maps(tmp_path / "h.mtlx", maps.extent_mm).mask, mask)
