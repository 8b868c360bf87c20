"""Bad input to the furniture loaders and to the ``library``, ``render`` and ``export``
commands: a typed error naming the file, element or value; exit code 2 with a one-line
``error:`` message; no temporary file left behind."""

from __future__ import annotations

import re
import shutil
import warnings
from pathlib import Path

import matplotlib.figure
import numpy as np
import pytest
from typer.testing import CliRunner

from assemblerl.cli import app
from assemblerl.errors import (
    AssemblerlError,
    FurnitureFormatError,
    FurnitureScaleWarning,
    UnknownFurnitureError,
)
from assemblerl.files import OutputPathError
from assemblerl.furniture.export import export_mjcf
from assemblerl.furniture.library import LibraryFolderError, list_furniture, load_furniture
from assemblerl.furniture.mjcf import load_mjcf
from assemblerl.furniture.model import Furniture, FurnitureValueError, InvalidSeedError, Part
from assemblerl.furniture.procedural import generate
from conftest import IKEA, PAPER, needs_shared

runner = CliRunner()
NAME = "proc_table_s0"  # top + leg1..leg4


def _fails(args: list[str], *needles: str) -> str:
    """Run the CLI, check it exits 2 with a one-line error naming every needle."""
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    assert isinstance(result.exception, SystemExit), result.exception  # no traceback
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    for needle in needles:
        assert needle in result.output, (needle, result.output)
    return result.output


def _files(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    """proc_table_s0 exported to the IKEA format (XML + STLs), built once."""
    folder = tmp_path_factory.mktemp("exported")
    export_mjcf(generate("table", 0), folder)
    return folder


@pytest.fixture
def library(exported, tmp_path) -> Path:
    """A fresh copy of the exported table, to be edited by a test."""
    folder = tmp_path / "lib"
    shutil.copytree(exported, folder)
    return folder


def _edit(library: Path, old: str, new: str, count: int = 1) -> Path:
    xml = library / f"{NAME}.xml"
    text = xml.read_text()
    assert old in text, old
    xml.write_text(text.replace(old, new, count))
    return xml


def _body_tag(library: Path, body: str) -> str:
    """The opening tag ``<body name="..." pos="..." quat="...">`` of ``body``."""
    text = (library / f"{NAME}.xml").read_text()
    start = text.index(f'<body name="{body}"')
    return text[start : text.index(">", start) + 1]


# --- 1. seed part ------------------------------------------------------------------------


def test_with_seed_names_the_seed_and_the_valid_parts():
    table = generate("table", 0)
    with pytest.raises(InvalidSeedError, match=r"'bogus'.*0 top, 1 leg1") as info:
        table.with_seed("bogus")
    assert isinstance(info.value, AssemblerlError)
    assert isinstance(info.value, KeyError) and isinstance(info.value, ValueError)
    for bad in (99, 5, -1):
        with pytest.raises(InvalidSeedError, match=rf"seed part {bad} .*0\.\.4"):
            table.with_seed(bad)
    assert table.with_seed(4).seed_part.name == "leg4"
    assert table.with_seed("leg2").seed == 2


@pytest.mark.parametrize(
    ("seed", "needle"),
    [
        ("bogus", "'bogus'"),
        ("99", "seed part 99"),
        ("-1", "seed part -1"),
        ("--1", "seed part '--1'"),  # not a number: int() refused it after isdigit passed
        ("²", "seed part '²'"),
    ],
)
def test_cli_bad_seed_exits_2(seed, needle):
    _fails(["library", "show", "--seed", seed, "--no-count"], needle, "0 top", "4 leg4")


# --- 2. sites per part -------------------------------------------------------------------


@pytest.mark.parametrize("n", [0, -3])
def test_procedural_sites_per_part_is_a_typed_value_error(n):
    with pytest.raises(FurnitureValueError, match=rf"sites_per_part={n}") as info:
        generate("table", 0, sites_per_part=n)
    assert isinstance(info.value, AssemblerlError) and isinstance(info.value, ValueError)
    assert "--sites-per-part 4" in str(info.value)


def test_xml_sites_per_part_below_one(library):
    with pytest.raises(FurnitureValueError, match="sites_per_part=0"):
        load_mjcf(library / f"{NAME}.xml", sites_per_part=0)


@pytest.mark.parametrize("n", [129, 10**20])
def test_sites_per_part_beyond_what_an_env_takes_is_refused_at_once(n, library):
    # 10**20 distractor sites per part used to be made, without end
    for load in (lambda: load_furniture(NAME, library, n), lambda: load_furniture(NAME, None, n)):
        with pytest.raises(FurnitureValueError, match=rf"sites_per_part={n}, needs 1 to 128"):
            load()


@pytest.mark.parametrize("n", ["0", "-3"])
@pytest.mark.parametrize("command", ["show", "render", "export"])
def test_cli_bad_sites_per_part_exits_2(command, n, tmp_path):
    args = {
        "show": ["library", "show", "--no-count"],
        "render": ["render", "-o", str(tmp_path / "t.png")],
        "export": ["export", "-o", str(tmp_path / "out")],
    }[command]
    _fails([*args, "--sites-per-part", n], f"sites_per_part={n}", NAME)
    assert _files(tmp_path) == []


# --- 3. zero rotation axis ---------------------------------------------------------------


@pytest.mark.parametrize("where", ["body", "site"])
def test_zero_axisangle_axis_names_file_and_element(library, where):
    if where == "body":
        tag = _body_tag(library, "top")
        start = tag.index(' quat="')
        quat = tag[start : tag.index('"', start + 7) + 1]
        xml = _edit(library, tag, tag.replace(quat, ' axisangle="0 0 0 90"'))
        element = "<body name='top'>"
    else:
        text = (library / f"{NAME}.xml").read_text()
        start = text.index("<site ")
        tag = text[start : text.index("/>", start) + 2]
        q = tag.index(' quat="')
        quat = tag[q : tag.index('"', q + 7) + 1]
        xml = _edit(library, tag, tag.replace(quat, ' axisangle="0 0 0 90"'))
        element = "<site name="
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no division by zero on the way
        with pytest.raises(FurnitureFormatError, match="axisangle='0 0 0 90'") as info:
            load_mjcf(xml)
    assert info.value.path == str(xml)
    assert element in str(info.value) and "zero length" in str(info.value)
    _fails(["library", "show", NAME, "--library", str(library), "--no-count"], "axisangle")


# --- 4. duplicate body names -------------------------------------------------------------


def test_duplicate_body_names_name_the_file_and_the_name(library):
    xml = _edit(library, '<body name="leg2"', '<body name="leg1"')
    with pytest.raises(FurnitureFormatError, match="'leg1'") as info:
        load_mjcf(xml)
    assert info.value.path == str(xml) and "two <body> elements" in str(info.value)
    _fails(["library", "show", NAME, "--library", str(library), "--no-count"], str(xml), "leg1")


def test_model_duplicate_part_names_are_a_typed_value_error():
    table = generate("table", 0)
    parts = (table.parts[0], table.parts[1], table.parts[1])
    with pytest.raises(FurnitureValueError, match="duplicate part names: 'leg1'"):
        Furniture("dup", parts)


def test_model_duplicate_site_names_on_a_part_are_a_typed_value_error():
    leg = generate("table", 0).parts[1]
    twin = (leg.sites[0], leg.sites[0], *leg.sites[2:])
    with pytest.raises(FurnitureValueError, match="part 'leg1' has duplicate site names: "):
        Part(leg.name, leg.mesh, leg.target_pose, twin)
    Part(leg.name, leg.mesh, leg.target_pose, leg.sites)  # its own sites are fine


def test_a_site_is_what_its_name_says():
    # the name is all a file keeps: a real site named without conn_site was lost on
    # read-back, and a fake flag the name does not carry came back as real
    from assemblerl.furniture.model import Site

    eye = np.eye(4)
    with pytest.raises(FurnitureValueError, match=r"site 'a-b,s1': its last field 's1'"):
        Site("a-b,s1", eye, "a-b")
    with pytest.raises(FurnitureValueError, match=r"its name says group, angles, fake"):
        Site("a-b,conn_site2", eye, "a-b", (), True)
    with pytest.raises(FurnitureValueError, match=r"its name says group, angles, fake"):
        Site("a-b,0,90,conn_site1", eye, "b-a", (0.0, 90.0))
    site = Site.from_name("a-b,0,90,conn_site_fake1", eye)
    assert (site.group, site.angles, site.is_fake) == ("a-b", (0.0, 90.0), True)
    assert Site("a-b,0,90,conn_site1", eye, "a-b", (0, 90)).angles == (0.0, 90.0)


def test_model_parts_without_sites_are_a_typed_value_error():
    table = generate("table", 0)
    bare = tuple(Part(p.name, p.mesh, p.target_pose, ()) for p in table.parts)
    with pytest.raises(FurnitureValueError, match="no sites, so no part can be attached"):
        Furniture("bare", bare)


# --- 5. zero-area geometry ---------------------------------------------------------------


def test_zero_mesh_scale_is_rejected_naming_file_mesh_and_body(library):
    xml = _edit(
        library,
        f'name="top" file="{NAME}/top.stl" scale="1 1 1"',
        f'name="top" file="{NAME}/top.stl" scale="0 0 0"',
    )
    with pytest.raises(FurnitureFormatError, match="zero surface area") as info:
        load_mjcf(xml)
    assert info.value.path == str(xml)
    message = str(info.value)
    assert "<mesh name='top'>" in message and "top.stl" in message and "body 'top'" in message
    _fails(["library", "show", NAME, "--library", str(library), "--no-count"], "scale='0 0 0'")


@pytest.mark.parametrize("factor", [1000.0, 100.0, 0.01])
def test_a_furniture_in_other_units_loads_with_a_scale_warning(library, factor):
    """The whole file in millimetres, centimetres (or metres read as hectometres):
    meshes and every pose scaled."""
    xml = library / f"{NAME}.xml"
    metres = load_mjcf(xml)
    text = xml.read_text().replace('scale="1 1 1"', f'scale="{factor:g} {factor:g} {factor:g}"')
    text = re.sub(
        r' pos="([^"]+)"',
        lambda m: ' pos="' + " ".join(repr(float(v) * factor) for v in m[1].split()) + '"',
        text,
    )
    xml.write_text(text)
    with pytest.warns(FurnitureScaleWarning) as record:
        furniture = load_mjcf(xml)
    assert furniture.n_parts == metres.n_parts and len(record) == 1
    span = factor * np.linalg.norm(metres.assembled_mesh().extents)
    message = str(record[0].message)
    assert message.startswith(f"{xml}: the assembled furniture spans {span:.3g} m"), message
    assert "d_th" in message and "<mesh scale=...>" in message
    with warnings.catch_warnings():  # as outside the tests (pyproject makes it an error)
        warnings.simplefilter("default", FurnitureScaleWarning)
        args = ["library", "show", NAME, "--library", str(library), "--no-count"]
        result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert result.output.startswith(f"warning: {message}\n"), result.output  # one line


def test_a_furniture_in_metres_loads_without_a_warning(exported):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_mjcf(exported / f"{NAME}.xml")


def test_degenerate_stl_is_rejected_naming_file_mesh_and_body(library):
    stl = library / NAME / "leg1.stl"
    stl.write_text(
        "solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\n"
        "vertex 2 0 0\nendloop\nendfacet\nendsolid x\n"
    )
    with pytest.raises(FurnitureFormatError, match="zero surface area") as info:
        load_mjcf(library / f"{NAME}.xml")
    assert info.value.path == str(stl)
    assert "mesh 'leg1'" in str(info.value) and "body 'leg1'" in str(info.value)


@pytest.mark.parametrize(
    "geom",
    [
        '<geom type="box" size="0 0 0"/>',
        '<geom type="box" size="-0.02 -0.02 -0.2"/>',
        '<geom type="sphere" size="-0.05"/>',
        '<geom type="cylinder" size="0.02 -0.2"/>',
        '<geom type="capsule" size="0.02 0"/>',
    ],
)
def test_a_primitive_without_positive_sizes_is_rejected(library, geom):
    tag = _body_tag(library, "leg1")
    text = (library / f"{NAME}.xml").read_text()
    geom_start = text.index("<geom", text.index(tag))
    old = text[geom_start : text.index("/>", geom_start) + 2]
    xml = _edit(library, old, geom)
    with pytest.raises(FurnitureFormatError, match="needs positive sizes") as info:
        load_mjcf(xml)
    assert info.value.path == str(xml)


def _replace_leg_geom(library: Path, geom: str) -> Path:
    tag = _body_tag(library, "leg1")
    text = (library / f"{NAME}.xml").read_text()
    geom_start = text.index("<geom", text.index(tag))
    return _edit(library, text[geom_start : text.index("/>", geom_start) + 2], geom)


@pytest.mark.parametrize(
    ("geom", "needle"),
    [
        ('<geom type="box" size="0.02 0.2"/>', "type='box'.*: this type needs 3 sizes"),
        ('<geom type="ellipsoid" size="0.02"/>', "type='ellipsoid'.*: this type needs 3 sizes"),
        ('<geom type="cylinder" size="0.02"/>', "type='cylinder'.*: this type needs 2 sizes"),
        ('<geom type="capsule" size="0.02"/>', "type='capsule'.*: this type needs 2 sizes"),
        ('<geom type="capsule" size="0.02" fromto="0 0 0 0 0 0.5"/>', "fromto=: not supported"),
    ],
)
def test_a_primitive_is_read_with_the_sizes_mujoco_reads(library, geom, needle):
    # a box of 2 sizes failed inside numpy; a cylinder of 1 size took its radius as its
    # half-length, and fromto was ignored (a capsule about its centre, 8 cm not 52 cm)
    xml = _replace_leg_geom(library, geom)
    with pytest.raises(FurnitureFormatError, match=needle) as info:
        load_mjcf(xml)
    assert info.value.path == str(xml) and "type=" in str(info.value)


def test_primitives_have_the_sizes_given(exported, tmp_path):
    # each primitive alone as the leg: its extents in the leg's frame
    shapes = {
        '<geom type="box" size="0.02 0.03 0.2"/>': (0.04, 0.06, 0.4),
        '<geom type="cylinder" size="0.02 0.2"/>': (0.04, 0.04, 0.4),
        '<geom type="capsule" size="0.02 0.2"/>': (0.04, 0.04, 0.44),
        '<geom type="ellipsoid" size="0.02 0.03 0.2"/>': (0.04, 0.06, 0.4),
    }
    for k, (geom, extents) in enumerate(shapes.items()):
        folder = shutil.copytree(exported, tmp_path / str(k))
        leg = load_mjcf(_replace_leg_geom(folder, geom)).parts[1]
        np.testing.assert_allclose(leg.mesh.extents, extents, atol=2e-3, err_msg=geom)


@pytest.mark.parametrize("tag", ["frame", "include"])
def test_elements_whose_content_would_be_lost_are_errors(library, tag):
    body = _body_tag(library, "leg1")
    inner = '<frame pos="0 0 0.1"><site name="x" pos="0 0 0"/></frame>'
    new = body + (inner if tag == "frame" else '<include file="more.xml"/>')
    xml = _edit(library, body, new)
    with pytest.raises(FurnitureFormatError, match=f"<{tag}>: not supported") as info:
        load_mjcf(xml)
    assert info.value.path == str(xml)


@pytest.mark.parametrize(
    ("old", "new", "needle"),
    [
        ('scale="1 1 1"', 'scale="1 0 1"', "scale='1 0 1' gives mesh 'top.stl'"),  # flat
        ('scale="1 1 1"', 'scale="1e308 1e308 1e308"', "overflow to non-finite coordinates"),
        ('<body name="top" pos="0.0 0.0 0.4445"', '<body name="top" pos="1e308 0 0"', "overflow"),
    ],
)
def test_degenerate_or_overflowing_geometry_is_an_error_naming_the_file(library, old, new, needle):
    # each loaded before with at most a scale warning, then failed deep inside numpy,
    # matplotlib or the encoder (Eigenvalues did not converge), or trained on a flat part
    xml = _edit(library, old, new)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow warnings on the way either
        with pytest.raises(FurnitureFormatError, match=re.escape(needle)) as info:
            load_mjcf(xml)
    assert info.value.path == str(xml)


def test_a_part_built_in_code_is_checked_like_a_loaded_one():
    leg = generate("table", 0).parts[1]
    stretched = np.diag([2.0, 2.0, 2.0, 1.0]) @ leg.target_pose
    with pytest.raises(FurnitureValueError, match="part 'leg1' pose is not a rigid transform"):
        Part(leg.name, leg.mesh, stretched, leg.sites)
    flat = leg.mesh.copy()
    flat.vertices = np.zeros_like(flat.vertices)
    nan = leg.mesh.copy()
    nan.vertices = np.full_like(nan.vertices, np.nan)
    for mesh, needle in [
        (flat, "mesh surface area is 0"),
        (nan, "mesh has non-finite vertices"),
        (None, "mesh must be a trimesh.Trimesh, got NoneType"),
    ]:
        with pytest.raises(FurnitureValueError, match=re.escape(f"part 'leg1': {needle}")):
            Part(leg.name, mesh, leg.target_pose, leg.sites)
    with pytest.raises(FurnitureValueError, match="sites must be Site objects, got 'a'"):
        Part(leg.name, leg.mesh, leg.target_pose, ["a"] * 6)
    site = leg.sites[0]
    with pytest.raises(FurnitureValueError, match="pose is not a rigid transform"):
        type(site)(site.name, np.zeros((4, 4)), site.group)


# --- 5b. site names, compiler angle, mirrored meshes -------------------------------------

SITE = "table-leg,0,90,180,270,conn_site1"


@pytest.mark.parametrize(
    ("name", "needle"),
    [
        ("conn_site1", "has no group pair"),  # the review's case: no group at all
        ("table,0,90,conn_site1", "has no group pair"),
        ("-leg,0,conn_site1", "not two non-empty groups"),
        ("table-,0,conn_site1", "not two non-empty groups"),
        ("table-leg-top,0,conn_site1", "not two non-empty groups"),
        ("table-leg,0,ninety,conn_site1", "angle 'ninety' is not a number"),
        ("table-leg,0,90,conn_site1,x", "last field 'x' is not the conn_site label"),
    ],
)
def test_malformed_site_name_names_file_site_and_body(library, name, needle):
    xml = _edit(library, f'name="{SITE}"', f'name="{name}"')
    with pytest.raises(FurnitureFormatError) as info:
        load_mjcf(xml)
    message = str(info.value)
    assert info.value.path == str(xml)
    assert needle in message and f"<site name={name!r}> of body 'top'" in message, message
    assert "conn_site<N>" in message  # says what the convention is
    _fails(["library", "show", NAME, "--library", str(library), "--no-count"], needle)


def test_site_names_without_angles_and_other_sites_still_load(library):
    xml = _edit(library, f'name="{SITE}"', 'name="table-leg,conn_site1"')
    text = xml.read_text().replace('<body name="top"', '<body name="top"', 1)
    start = text.index("<site ")
    text = text[:start] + '<site name="top_corner_site" pos="0 0 0" />' + text[start:]
    xml.write_text(text)  # a non-connection site (no conn_site) is ignored, as before
    top = load_mjcf(xml).parts[0]
    assert top.sites[0].name == "table-leg,conn_site1"
    assert top.sites[0].group == "table-leg" and top.sites[0].angles == ()


# The shipped files all pass the check: test_furniture loads every one of them.


@pytest.mark.parametrize("angle", ["bogus", "degrees", "Radian"])
def test_unknown_compiler_angle_is_an_error(library, angle):
    xml = _edit(
        library,
        '<mujoco model="proc_table_s0">',
        f'<mujoco model="proc_table_s0"><compiler angle="{angle}"/>',
    )
    with pytest.raises(FurnitureFormatError, match=f"<compiler angle='{angle}'>") as info:
        load_mjcf(xml)
    assert info.value.path == str(xml) and "'degree' or 'radian'" in str(info.value)


def test_radian_compiler_angle_reads_euler_in_radians(library):
    tag = _body_tag(library, "top")
    start = tag.index(' quat="')
    quat = tag[start : tag.index('"', start + 7) + 1]
    deg = load_mjcf(_edit(library, tag, tag.replace(quat, ' euler="0 0 90"'))).parts[0]
    xml = _edit(
        library,
        '<mujoco model="proc_table_s0">',
        '<mujoco model="proc_table_s0"><compiler angle="radian"/>',
    )
    text = xml.read_text().replace('euler="0 0 90"', f'euler="0 0 {np.pi / 2!r}"')
    xml.write_text(text)
    rad = load_mjcf(xml).parts[0]
    np.testing.assert_allclose(rad.target_pose, deg.target_pose, atol=1e-12)
    assert abs(deg.target_pose[0, 1] + 1.0) < 1e-12  # 90 degrees about z


@pytest.mark.parametrize("scale", ["-1 1 1", "1 -1 -1", "-1 -1 -1"])
def test_negative_mesh_scale_mirrors_and_keeps_normals_outwards(library, scale):
    plain = load_mjcf(library / f"{NAME}.xml").parts[1].mesh
    xml = _edit(
        library,
        f'name="leg1" file="{NAME}/leg1.stl" scale="1 1 1"',
        f'name="leg1" file="{NAME}/leg1.stl" scale="{scale}"',
    )
    mirrored = load_mjcf(xml).parts[1].mesh
    factors = np.array([float(v) for v in scale.split()])
    np.testing.assert_allclose(mirrored.vertices, plain.vertices * factors)
    # outward normals: the enclosed volume stays positive and equal to the original's
    assert plain.volume > 0
    assert mirrored.volume == pytest.approx(plain.volume, rel=1e-9)
    assert mirrored.area == pytest.approx(plain.area, rel=1e-9)


# --- 6. and 7. output paths --------------------------------------------------------------


def test_render_to_an_existing_folder_fails_first_and_leaves_nothing(tmp_path):
    folder = tmp_path / "adir"
    folder.mkdir()
    # the output is checked before the furniture is even looked up
    _fails(["render", "no_such_furniture", "-o", str(folder)], str(folder), "is a folder")
    assert _files(tmp_path) == ["adir"]


def test_render_keeps_the_suffix_and_its_format(tmp_path):
    out = tmp_path / "pic.jpg"
    result = runner.invoke(app, ["render", "-o", str(out), "--no-sites"])
    assert result.exit_code == 0, result.output
    assert out.read_bytes()[:3] == b"\xff\xd8\xff"  # JPEG, not PNG
    assert _files(tmp_path) == ["pic.jpg"]


def test_render_unsupported_suffix_is_an_error(tmp_path):
    _fails(["render", "-o", str(tmp_path / "pic.xyz")], "pic.xyz", "'.xyz'", ".png")
    assert _files(tmp_path) == []


def test_failed_render_removes_its_temporary_file(tmp_path, monkeypatch):
    def broken(self, fname, *args, **kwargs):
        Path(fname).write_bytes(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", broken)
    out = tmp_path / "t.png"
    _fails(["render", "-o", str(out), "--no-sites"], str(out), "disk full")
    assert _files(tmp_path) == []


def test_render_below_a_file_is_an_error(tmp_path):
    (tmp_path / "afile").write_text("keep")
    out = tmp_path / "afile" / "x.png"
    _fails(["render", "-o", str(out)], str(out), "is a file, not a folder")
    assert _files(tmp_path) == ["afile"] and (tmp_path / "afile").read_text() == "keep"


@pytest.mark.parametrize("sub", ["", "deeper"])
def test_export_to_a_file_is_an_error(tmp_path, sub):
    (tmp_path / "afile").write_text("keep")
    out = tmp_path / "afile" / sub if sub else tmp_path / "afile"
    _fails(["export", "-o", str(out)], str(out), "is a file")
    assert _files(tmp_path) == ["afile"] and (tmp_path / "afile").read_text() == "keep"


def test_export_over_a_folder_named_like_the_xml_writes_nothing(tmp_path):
    (tmp_path / f"{NAME}.xml").mkdir()
    with pytest.raises(OutputPathError, match="is a folder"):
        export_mjcf(generate("table", 0), tmp_path)
    assert _files(tmp_path) == [f"{NAME}.xml"]


def _contents(folder: Path) -> dict[str, bytes]:
    return {str(f.relative_to(folder)): f.read_bytes() for f in folder.rglob("*") if f.is_file()}


def test_export_replaces_no_file_it_did_not_write(library):
    """An XML without the export's mark (an original, here the exported copy with its
    mark removed) or a mesh folder without an exported XML beside it stays as it was."""
    xml = _edit(library, "<!-- written by assemblerl export -->", "<!-- by hand -->")
    before = _contents(library)
    with pytest.raises(OutputPathError, match="was not written by assemblerl export") as info:
        export_mjcf(generate("table", 0), library)
    assert info.value.path == str(xml)
    _fails(["export", NAME, "--out", str(library)], str(xml), "move it away")
    # its own source: exporting a furniture into the folder it was read from
    _fails(["export", NAME, "--library", str(library), "--out", str(library)], str(xml))
    xml.unlink()
    with pytest.raises(OutputPathError, match=f"exists without an exported {NAME}.xml"):
        export_mjcf(generate("table", 0), library)
    del before[xml.name]
    assert _contents(library) == before


@needs_shared
def test_export_onto_an_ikea_original_leaves_it_alone(tmp_path):
    for f in (IKEA / "table_lack_0825").iterdir():
        (tmp_path / "table_lack_0825").mkdir(exist_ok=True)
        shutil.copy(f, tmp_path / "table_lack_0825" / f.name)
    shutil.copy(IKEA / "table_lack_0825.xml", tmp_path)
    before = _contents(tmp_path)
    _fails(["export", "table_lack_0825", "--library", str(tmp_path), "--out", str(tmp_path)])
    assert _contents(tmp_path) == before


def test_export_replaces_an_earlier_export(exported, tmp_path):
    shutil.copytree(exported, tmp_path / "out")
    (tmp_path / "out" / NAME / "stray.stl").write_text("an earlier export's folder")
    export_mjcf(generate("table", 0), tmp_path / "out")
    assert _contents(tmp_path / "out") == _contents(exported)


# --- 8. library folders ------------------------------------------------------------------


def test_library_that_is_a_file(tmp_path):
    afile = tmp_path / "lib.txt"
    afile.write_text("")
    with pytest.raises(LibraryFolderError, match="not a folder") as info:
        list_furniture(afile)
    assert isinstance(info.value, AssemblerlError) and isinstance(info.value, FileNotFoundError)
    _fails(["library", "list", "--library", str(afile)], str(afile), "is a file, not a folder")
    _fails(["library", "show", "x", "--library", str(afile)], "is a file, not a folder")
    with pytest.raises(LibraryFolderError, match="does not exist"):
        list_furniture(tmp_path / "missing")


def test_only_regular_xml_files_are_furniture(library):
    (library / "dir.xml").mkdir()
    assert list_furniture(library) == [NAME]
    with pytest.raises(UnknownFurnitureError, match=f"known: {NAME}$"):
        load_furniture("dir", library)


def test_empty_library_says_so(tmp_path):
    result = runner.invoke(app, ["library", "list", "--library", str(tmp_path)])
    assert result.exit_code == 0
    assert "0 furniture" in result.output and "no *.xml files" in result.output


# --- 9. short paper names ----------------------------------------------------------------


def test_short_names_are_resolved_like_the_env(library, tmp_path):
    """``lack`` means table_lack_0825 (here a renamed copy of the procedural table)."""
    for path in library.iterdir():
        if path.name.startswith(NAME):
            path.rename(library / path.name.replace(NAME, "table_lack_0825"))
    xml = library / "table_lack_0825.xml"
    xml.write_text(xml.read_text().replace(f'"{NAME}/', '"table_lack_0825/'))
    args = ["library", "show", "lack", "--library", str(library), "--no-count"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    out = tmp_path / "lack.png"
    result = runner.invoke(app, ["render", "lack", "-l", str(library), "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert out.read_bytes()[:4] == b"\x89PNG"


def test_unknown_short_name_says_what_it_stands_for():
    _fails(["library", "show", "lack"], "'table_lack_0825'", "'lack' is short for", NAME)


@needs_shared
def test_short_paper_name_with_the_paper_library():
    result = runner.invoke(app, ["library", "show", "lack", "--library", str(PAPER), "--no-count"])
    assert result.exit_code == 0, result.output
    assert "table_lack_0825" in result.output and "seed part: 4_part4" in result.output


def test_library_errors_keep_their_old_types():
    """Existing callers catch these as ValueError / KeyError / FileNotFoundError."""
    assert issubclass(FurnitureValueError, ValueError)
    assert issubclass(InvalidSeedError, KeyError)
    assert issubclass(LibraryFolderError, FileNotFoundError)
    assert issubclass(OutputPathError, AssemblerlError)


# --- 10. repeated names, paths, folders (session 18 review) ------------------------------


def test_a_mesh_declared_twice_is_an_error(library):
    """MuJoCo refuses it; the loader used to keep the last one (a leg got the top's mesh)."""
    xml = _edit(
        library,
        f'<mesh name="leg1" file="{NAME}/leg1.stl" scale="1 1 1" />',
        f'<mesh name="leg1" file="{NAME}/leg1.stl" scale="1 1 1" />\n'
        f'    <mesh name="leg1" file="{NAME}/top.stl" scale="1 1 1" />',
    )
    with pytest.raises(FurnitureFormatError, match="<mesh name='leg1'> is declared twice"):
        load_mjcf(xml)


def test_a_site_twice_in_one_body_is_an_error(library):
    site = '<site name="leg-table,0,90,180,270,conn_site1" pos="0.0 0.0 0.217"'
    xml = library / f"{NAME}.xml"
    text = xml.read_text()
    start = text.index(site)
    line = text[start : text.index("/>", start) + 2]
    xml.write_text(text.replace(line, line + "\n      " + line, 1))
    with pytest.raises(FurnitureFormatError, match="appears twice in body 'leg1'"):
        load_mjcf(xml)


def test_default_mesh_classes_are_not_assets(library):
    _edit(library, "<asset>", '<default>\n    <mesh scale="1 1 1" />\n  </default>\n  <asset>')
    assert load_mjcf(library / f"{NAME}.xml").n_parts == 5


@pytest.mark.parametrize("value", ["6", None, 2.5, True])
def test_xml_sites_per_part_must_be_an_integer(library, value):
    with pytest.raises(FurnitureValueError, match="sites_per_part must be an integer"):
        load_mjcf(library / f"{NAME}.xml", sites_per_part=value)


def test_missing_xml_path_and_folder_say_so(tmp_path):
    with pytest.raises(FurnitureFormatError, match="file not found"):
        load_furniture(str(tmp_path / "nope.xml"))
    (tmp_path / "dir.xml").mkdir()
    with pytest.raises(FurnitureFormatError, match="is a folder"):
        load_furniture(str(tmp_path / "dir.xml"))
    with pytest.raises(FurnitureFormatError, match="is a folder, not an XML file"):
        load_mjcf(tmp_path / "dir.xml")
    _fails(["library", "show", str(tmp_path / "nope.xml"), "--no-count"], "file not found")


def test_a_missing_library_folder_is_an_error_for_procedural_names_too(tmp_path):
    """A mistyped folder (or ASSEMBLERL_LIBRARY) used to be passed over silently."""
    with pytest.raises(LibraryFolderError, match="does not exist"):
        load_furniture(NAME, tmp_path / "missing")
    _fails(
        ["library", "show", NAME, "--library", str(tmp_path / "missing"), "--no-count"],
        "does not exist",
    )


@pytest.mark.parametrize("alias", ["proc_table_s00", "proc_table_s0\n", "proc_table_s\u0663"])
def test_procedural_names_have_one_spelling(alias):
    with pytest.raises(UnknownFurnitureError):
        load_furniture(alias)


def test_a_library_file_named_like_a_short_name_is_not_hidden(library):
    """``lack.xml`` of one's own is loaded as ``lack``, not taken for table_lack_0825."""
    for path in library.iterdir():
        if path.name.startswith(NAME):
            path.rename(library / path.name.replace(NAME, "lack"))
    xml = library / "lack.xml"
    xml.write_text(xml.read_text().replace(f'"{NAME}/', '"lack/'))
    result = runner.invoke(
        app, ["library", "show", "lack", "--library", str(library), "--no-count"]
    )
    assert result.exit_code == 0, result.output
    assert "(5 parts)" in result.output


def test_a_failed_export_removes_the_folders_it_made(tmp_path, monkeypatch):
    import trimesh

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(trimesh.Trimesh, "export", broken)
    with pytest.raises(OSError, match="disk full"):
        export_mjcf(generate("table", 0), tmp_path / "new" / "a" / "b")
    assert _files(tmp_path) == []


@pytest.mark.parametrize(
    ("attrs", "needle"),
    [('xyaxes="1 0 0 0 1 0"', "xyaxes=: not supported"), ('euler="0 0 90"', "both quat and euler")],
)
def test_orientations_that_are_not_read_are_errors(library, attrs, needle):
    tag = _body_tag(library, "leg1")
    _edit(library, tag, tag[:-1] + f" {attrs}>")
    with pytest.raises(FurnitureFormatError, match=needle):
        load_mjcf(library / f"{NAME}.xml")


def test_another_euler_sequence_is_an_error(library):
    _edit(library, "<asset>", '<compiler eulerseq="zyx" />\n  <asset>')
    with pytest.raises(FurnitureFormatError, match="eulerseq='zyx'"):
        load_mjcf(library / f"{NAME}.xml")


def test_a_connection_site_outside_every_body_is_an_error(library):
    site = '<site name="table-leg,0,90,conn_site9" pos="0 0 0" size="0.01"/>'
    xml = _edit(library, "<worldbody>", "<worldbody>" + site)
    with pytest.raises(FurnitureFormatError, match="'table-leg,0,90,conn_site9' sits in"):
        load_mjcf(xml)
