"""The fast OBJ reader gives exactly trimesh's arrays wherever it reads a file."""

from __future__ import annotations

import glob
import os
import re
import warnings

import numpy as np
import pytest

import clbump
from clbump import shapes
from clbump.mesh import _trimesh_parts
from clbump.objfast import read_obj_text, read_simple_obj
from conftest import MESHES, SHARED, make_scene


def obj_files():
    files = sorted(glob.glob(os.path.join(MESHES, "*.obj")))
    files += sorted(glob.glob(os.path.join(SHARED, "meshes", "*", "*.obj")))
    return files


def assert_same_mesh(fast: list, ref: list, exact: bool):
    """The fast reader's parts, each (positions, uvs, normals, faces), against trimesh's: as
    many parts, in the same order, each with the same faces in the same order, the same values
    at every corner and as many vertices; with ``exact``, the same arrays (where a file's corners
    use one index for all three, the vertices' order is fixed)."""
    assert len(fast) == len(ref)
    for f, r in zip(fast, ref):
        assert len(f[0]) == len(r[0]) and f[3].shape == r[3].shape and f[3].dtype == r[3].dtype
        for a, b in zip(f[:3], r[:3]):
            assert (a is None) == (b is None)
            if a is not None:
                assert a.dtype == b.dtype and np.array_equal(a[f[3]], b[r[3]])
                if exact:
                    assert np.array_equal(a, b)
        if exact:
            assert np.array_equal(f[3], r[3])


def trimesh_reads(path: str, obj) -> list:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return _trimesh_parts(path, obj.data if obj.rewritten else None)  # as load_mesh calls it


@pytest.mark.parametrize("path", obj_files(), ids=os.path.basename)
def test_fast_reader_agrees_with_trimesh(path):
    obj = read_obj_text(path)
    fast = read_simple_obj(obj)
    if path.startswith(MESHES):
        assert fast is not None, "the project's own meshes are plain OBJ files"
    if fast is None:
        return  # trimesh reads it
    assert_same_mesh(fast, trimesh_reads(path, obj), exact=path.startswith(MESHES))


def test_anything_unusual_goes_to_trimesh(tmp_path):
    base = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\n"
    cases = {
        "two-corners": base + "f 1/1 2/2\nf 1/1 2/2 3/3\n",
        "keyword-alone": base + "f 1/1 2/2 3/3\nf \n",
        "v-x-y-z-w": base.replace("v 1 0 0", "v 1 0 0 1") + "f 1/1 2/2 3/3\n",
        "corner-formats": base + "vn 0 0 1\nf 1/1 2/2 3/3\nf 1/1/1 2/2/1 3/3/1\n",
        "no-vt-index": base + "vn 0 0 1\nf 1//1 2//1 3//1\n",
        "index-0": base + "f 0/1 2/2 3/3\n",
        "too-far-back": base + "f -4/-3 -2/-2 -1/-1\n",
        "usemtl-in-a-comment": base + "f 1/1 2/2 3/3\n# usemtl b\nf 1/1 3/3 2/2\n",
        "unknown-line": base + "l 1 2\nf 1/1 2/2 3/3\n",
        "bad-number": base.replace("v 1 0 0", "v 1 x 0") + "f 1/1 2/2 3/3\n",
        "bad-unused-vn": base + "vn e 0 1\nf 1/1 2/2 3/3\n",  # (trimesh refuses it)
        # counts right in total, wrong line by line: read whole, these were wrong triangles
        "v-counts": base.replace("v 0 0 0\nv 1 0 0", "v 0 0\nv 0 1 0 0") + "f 1/1 2/2 3/3\n",
        "f-counts": base + "f 1/1 2/2\nf 3/3 1/1 2/2 3/3\n",
        "f-fields": base + "f 1/1/1 2 3/3\n",
        "huge-index": base + "f 1/1 2/2 99999999999999999999/99999999999999999999\n",
        "comment-after": base + "f 1/1 2/2 3/3 # a triangle\n",
    }
    for name, text in cases.items():
        p = tmp_path / f"{name}.obj"
        p.write_text(text)
        assert read_simple_obj(read_obj_text(str(p))) is None, name
    p = tmp_path / "plain.obj"
    p.write_text(base + "f 1/1 2/2 3/3\n")
    ((v, uv, n, f),) = read_simple_obj(read_obj_text(str(p)))
    assert v.shape == (3, 3) and uv.shape == (3, 2) and n is None and f.tolist() == [[0, 1, 2]]


@pytest.mark.parametrize("variant", ["unused vertex", "CRLF", "no last newline", "interleaved", "comments, groups",
                                     "indented", "split indices", "negative indices", "u v w", "blanks", "quads",
                                     "split quads", "colours", "mixed polygons", "split mixed polygons", "pentagons",
                                     "no vt"])
def test_plain_files_in_other_shapes_read_as_trimesh_reads_them(tmp_path, variant):
    """Plain files as other tools write them give trimesh's arrays from the fast reader too:
    trimesh keeps only the vertices that faces use (in file order), and the reader, which had
    kept every vertex, now does the same. Indented lines, which trimesh does not read, come to
    both readers without their indent. Corners whose v, vt and vn differ make a vertex per
    distinct triple, as trimesh makes them (listed in another order)."""
    v = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nv 2 2 2\n"
    vt = "vt 0 0\nvt 1 0\nvt 0 1\nvt 1 1\nvt 0.5 0.5\n"
    vn = "vn 0 0 1\nvn 0 0 1\nvn 0 0.6 0.8\nvn 0 0 1\nvn 1 0 0\n"
    f = "f 1/1/1 2/2/2 5/5/5\nf 2/2/2 4/4/4 5/5/5\nf 3/3/3 1/1/1 5/5/5\nf 4/4/4 3/3/3 5/5/5\n"
    text = {"unused vertex": v + vt + vn + "f 4/4/4 2/2/2 5/5/5\nf 3/3/3 4/4/4 2/2/2\n",
            "CRLF": (v + vt + vn + f).replace("\n", "\r\n"),
            "no last newline": (v + vt + vn + f)[:-1],
            "interleaved": "".join(a + b + c for a, b, c in zip(*(s.splitlines(True) for s in (v, vt, vn)))) + f,
            "comments, groups": "# made by hand\nmtllib none.mtl\no thing\n" + v + "\n" + vt + "g part\n"
                                + vn + "usemtl a\ns 1\n" + f,
            "indented": "".join("  " + line for line in (v + vt + vn + f).splitlines(True)),
            "split indices": v + vt + "vt 0.25 0.75\n" + vn + "f 1/6/1 2/2/2 5/5/5\nf 2/2/3 4/4/4 5/5/5\n"
                             "f 3/3/3 1/1/5 5/5/5\nf 4/4/4 3/6/3 5/5/5\nf 4/4/4 2/2/3 5/1/5\n",
            "negative indices": v + vt + vn + "f -5/-5/-5 -4/-4/-4 -1/-1/-1\nf -4/-3/-4 -2/-2/-2 -1/-1/-1\n",
            "u v w": v + vt.replace("\n", " 0\n") + vn + f,
            "blanks": v + vt + vn + f.replace(" ", "   ").replace("\n", "  \n"),
            "quads": v + vt + vn + "f 1/1/1 2/2/2 4/4/4 3/3/3\nf 2/2/2 4/4/4 5/5/5 1/1/1\n",
            "split quads": v + vt + "vt 0.25 0.75\n" + "f 1/6 2/2 4/4 3/3\nf 2/2 4/1 5/5 1/6\n",
            "colours": v.replace("\n", " 0.5 0.25 1\n") + vt + vn + f,
            "mixed polygons": v + vt + vn + "f 1/1/1 2/2/2 4/4/4 3/3/3\nf 2/2/2 4/4/4 5/5/5\nf 1/1/1 2/2/2 5/5/5 4/4/4 3/3/3\n",
            "split mixed polygons": v + vt + "vt 0.25 0.75\n" + "f 1/6 2/2 4/4 3/3\nf 2/2 4/1 5/5\nf 1/1 2/6 5/5 4/4 3/3\n",
            "pentagons": v + vt + vn + "f 1/1/1 2/2/2 5/5/5 4/4/4 3/3/3\nf 2/2/2 4/4/4 5/5/5 1/1/1 3/3/3\n",
            "no vt": v + "f 4 2 5\nf 3 4 2 1\n"}[variant]
    path = tmp_path / "m.obj"
    path.write_bytes(text.encode())
    obj = read_obj_text(str(path))
    parts = read_simple_obj(obj)
    assert parts is not None and len(parts) == 1
    assert_same_mesh(parts, trimesh_reads(str(path), obj), exact="split" not in variant and variant != "negative indices")
    fast = parts[0]
    if variant == "unused vertex":
        assert len(fast[0]) == 4 and fast[3].tolist() == [[2, 0, 3], [1, 2, 0]]
    if variant == "quads":  # fans from corner 0; every quad's first triangle, then the second ones
        assert fast[3].tolist() == [[0, 1, 3], [1, 3, 4], [3, 2, 0], [4, 0, 1]]
    if variant == "mixed polygons":  # face by face
        assert fast[3].tolist() == [[0, 1, 3], [3, 2, 0], [1, 3, 4], [0, 1, 4], [0, 4, 3], [0, 3, 2]]


@pytest.mark.parametrize("variant", ["two", "faces before any", "one again later", "nameless", "on the first line",
                                     "quads in one, mixed in another", "split", "one without vt"])
def test_materials_make_trimesh_s_parts(tmp_path, variant):
    """A file of several materials (``usemtl``) gives trimesh's parts from the fast reader: a
    part per material name, the parts in the reverse order of their first faces, each split
    into triangles as trimesh splits its faces. trimesh starts no part at a ``usemtl`` with
    no blank after it, and a part named "" at one with only blanks after it; so does the reader.
    A part whose corners have no vt has no UVs (``load_mesh`` gives them zeros, and says so)."""
    v = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nv 2 2 2\n"
    vt = "vt 0 0\nvt 1 0\nvt 0 1\nvt 1 1\nvt 0.5 0.5\n"
    a, b, c = "f 1/1 2/2 5/5\n", "f 2/2 4/4 5/5\n", "f 3/3 1/1 5/5\nf 4/4 3/3 5/5\n"
    text, parts = {
        "two": (v + vt + "usemtl a\n" + a + c + "usemtl b\n" + b, 2),
        "faces before any": (v + vt + a + "usemtl b\n" + b + c, 2),
        "one again later": (v + vt + "usemtl a\n" + a + "usemtl b\n" + b + "usemtl a\n" + c, 2),
        "nameless": (v + vt + "usemtl a\n" + a + "usemtl\n" + b + "usemtl c\n" + c + "usemtl  \n" + a, 3),
        "on the first line": ("usemtl a\n" + v + vt + a + "usemtl b\n" + b + "usemtl a\n" + c, 2),
        "quads in one, mixed in another": (v + vt + "usemtl a\nf 1/1 2/2 4/4 3/3\nf 2/2 4/4 5/5 1/1\nusemtl b\n"
                                           "f 1/1 2/2 5/5 4/4 3/3\n" + b, 2),
        "split": (v + vt + "vt 0.25 0.75\nusemtl a\nf 1/6 2/2 5/5\n" + b + "usemtl b\nf 3/3 1/1 5/5\nf 4/6 3/3 5/1\n",
                  2),
        "one without vt": (v + vt + "usemtl a\n" + a + "usemtl b\nf 2 4 5\nf 3 1 5 4\nusemtl a\n" + c, 2),
    }[variant]
    path = tmp_path / "m.obj"
    path.write_text(text)
    obj = read_obj_text(str(path))
    fast = read_simple_obj(obj)
    assert fast is not None and len(fast) == parts
    assert_same_mesh(fast, trimesh_reads(str(path), obj), exact=variant != "split")
    if variant == "two":  # b's part first
        assert [len(p[3]) for p in fast] == [1, 3]


def test_lines_with_the_wrong_count_are_refused_naming_the_line(tmp_path):
    """A file whose lines hold the wrong count of numbers, though the total is right, is
    refused naming the line (the fast reader, reading the numbers whole, had drawn wrong
    triangles from it); an index too large for 64 bits is refused too (it had raised
    OverflowError)."""
    from clbump.errors import InputError
    from clbump.mesh import load_mesh

    base = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\n"
    cases = {"v 0 0\nv 0 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n":
             "line 1: 'v' needs 3 numbers (x y z), got 2",
             base + "f 1/1 2/2\nf 3/3 1/1 2/2 3/3\n": "line 7: a face needs at least 3 corners, got 2",
             base + "f 1/1 2/2 99999999999999999999/1\n": "line 7: face vertex index"}
    for i, (text, message) in enumerate(cases.items()):
        path = tmp_path / f"m{i}.obj"
        path.write_text(text)
        with pytest.raises(InputError, match=re.escape(message)):
            load_mesh(str(path))


def test_generated_meshes_round_trip(tmp_path):
    mesh = shapes.torus(segments=12, rings=6)
    path = tmp_path / "t.obj"
    shapes.write_obj(str(path), mesh)
    ((v, uv, n, f),) = read_simple_obj(read_obj_text(str(path)))
    assert np.array_equal(f, mesh.faces) and np.allclose(v, mesh.positions, atol=1e-8)


@pytest.mark.parametrize("variant", ["tabs", "byte-order mark", "both, CRLF"])
def test_tabs_and_a_byte_order_mark_read_as_the_plain_file(tmp_path, variant):
    """OBJ separates fields by any whitespace, and Windows tools may start a file with a UTF-8
    byte-order mark: such a file gives the plain file's mesh, its normals, quads and MTL bump
    map (trimesh 5 alone gave no triangles for tabs, and lost the first line after a mark)."""
    from clbump.mesh import load_mesh

    (tmp_path / "m.mtl").write_text("newmtl a\nmap_Bump\thm.png\n")
    plain = ("mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0.5\nvt 0 0\nvt 1 0\nvt 0 1\nvt 1 1\n"
             "vn 0 0 1\nvn 0 0 1\nvn 0 0 1\nvn 0 0.6 0.8\nusemtl a\nf 1/1/1 2/2/2 4/4/4 3/3/3\n")
    text = {"tabs": plain.replace(" ", "\t"), "byte-order mark": "\ufeff" + plain,
            "both, CRLF": "\ufeff" + plain.replace(" ", "\t").replace("\n", "\r\n")}[variant]
    (tmp_path / "plain.obj").write_text(plain)
    (tmp_path / "odd.obj").write_bytes(text.encode("utf-8"))
    a, b = load_mesh(str(tmp_path / "plain.obj")), load_mesh(str(tmp_path / "odd.obj"))
    assert a.n_faces == 2 and b.n_faces == 2
    for x, y in ((a.positions, b.positions), (a.normals, b.normals), (a.uvs, b.uvs), (a.faces, b.faces)):
        assert np.array_equal(x, y)
    assert a.bump_path == os.path.join(str(tmp_path), "hm.png") == b.bump_path


def test_an_mtl_with_two_bump_maps_uses_the_first_and_says_so(tmp_path):
    """A scene has one height map: of an MTL's two materials' bump maps the first is used for
    every face, and the mesh's notes (printed with the render's report) say so."""
    from clbump.mesh import load_mesh

    (tmp_path / "m.mtl").write_text("newmtl a\nmap_Bump -bm 0.5 first.png\nnewmtl b\nbump second.png\n"
                                    "newmtl c\nmap_Bump first.png\n")
    (tmp_path / "two.obj").write_text("mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nvt 1 0\n"
                                      "vt 0 1\nvt 1 1\nusemtl a\nf 1/1 2/2 3/3\nusemtl b\nf 2/2 4/4 3/3\n")
    mesh = load_mesh(str(tmp_path / "two.obj"))
    assert mesh.bump_path == str(tmp_path / "first.png")
    assert mesh.notes == [f"its MTL names 2 bump maps; the first, {tmp_path / 'first.png'}, is used for every face"]
    (tmp_path / "one.mtl").write_text("newmtl a\nmap_Bump first.png\n")
    (tmp_path / "one.obj").write_text((tmp_path / "two.obj").read_text().replace("m.mtl", "one.mtl"))
    assert load_mesh(str(tmp_path / "one.obj")).notes == []


def test_a_gltf_scene_places_each_geometry_by_its_nodes(tmp_path):
    """A glTF scene places its geometries by its nodes' transforms, one geometry perhaps at
    several nodes: each placement is a part of the mesh, moved by its node's transform (the
    normals by the inverse transpose, the winding reversed under a mirror). Drawn from the
    geometry alone, both parts had sat at the origin."""
    import trimesh

    from clbump.mesh import load_mesh

    torus = shapes.torus(segments=12, rings=6)
    geom = trimesh.Trimesh(torus.positions, torus.faces, vertex_normals=torus.normals, process=False,
                           visual=trimesh.visual.TextureVisuals(uv=torus.uvs))
    moved = trimesh.transformations.translation_matrix([3.0, 0.0, 0.0])
    turned = trimesh.transformations.translation_matrix([-3.0, 0.0, 0.0]) @ \
        trimesh.transformations.rotation_matrix(np.pi / 2, [1.0, 0.0, 0.0]) @ np.diag([1.0, 1.0, -1.0, 1.0])
    scene = trimesh.Scene()
    scene.add_geometry(geom, geom_name="torus", node_name="moved", transform=moved)
    scene.graph.update(frame_to="turned", frame_from=scene.graph.base_frame, geometry="torus", matrix=turned)
    scene.export(tmp_path / "two.glb")
    mesh = load_mesh(str(tmp_path / "two.glb"))
    assert mesh.n_vertices == 2 * torus.n_vertices and mesh.n_faces == 2 * torus.n_faces
    expected = {}
    for matrix in (moved, turned):
        expected[matrix[0, 3]] = torus.transformed(matrix)
    nv, nf = torus.n_vertices, torus.n_faces
    for k in range(2):
        part = slice(k * nv, (k + 1) * nv)
        want = expected[float(np.round(mesh.positions[part][:, 0].mean()))]
        np.testing.assert_allclose(mesh.positions[part], want.positions, atol=1e-5)
        np.testing.assert_allclose(mesh.normals[part], want.normals, atol=1e-5)
        np.testing.assert_allclose(mesh.uvs[part], want.uvs, atol=1e-6)
        assert np.array_equal(mesh.faces[k * nf:(k + 1) * nf] - k * nv, want.faces)  # (mirrored: reversed)
    assert not np.array_equal(expected[-3.0].faces, torus.faces)


def write_split_obj(path, mesh: clbump.Mesh) -> None:
    """``mesh`` as an OBJ that lists each distinct position, UV and normal once, as modelling
    tools write them, so corners on a UV seam have differing v, vt and vn indices."""
    tables, refs = [], []
    for a in (mesh.positions, mesh.uvs, mesh.normals):
        values, inverse = np.unique(a, axis=0, return_inverse=True)
        tables.append(values)
        refs.append(inverse.reshape(-1) + 1)
    text = ["".join(f"{kind} " + " ".join(repr(float(x)) for x in row) + "\n" for row in table)
            for kind, table in zip(("v", "vt", "vn"), tables)]
    corners = ["/".join(str(int(r[i])) for r in refs) for i in range(mesh.n_vertices)]
    text += [f"f {corners[a]} {corners[b]} {corners[c]}\n" for a, b, c in mesh.faces]
    path.write_text("".join(text))


def images_by_both_readers(renderer, monkeypatch, path: str, scene_of) -> list:
    """(method, image from the fast reader's mesh, image from trimesh's) for every method."""
    from clbump import mesh as mesh_module

    by_fast = clbump.load_mesh(path)
    with monkeypatch.context() as m:
        m.setattr(mesh_module, "read_simple_obj", lambda obj: None)
        by_trimesh = clbump.load_mesh(path)
    out = []
    for method in ("blinn", "emboss", "normalmap"):
        scene = scene_of(by_fast, method)
        out.append((method, renderer.render(scene, mesh=by_fast)[0], renderer.render(scene, mesh=by_trimesh)[0]))
    return out


@pytest.mark.parametrize("name", ["spot/spot_quadrangulated.obj", "blub/blub_control_mesh.obj", "bob/bob_tri.obj",
                                  "cube_mcguire/cube.obj", "teapot_mcguire/teapot.obj", "chair_mixed_uv/chair_model.obj"])
def test_shared_meshes_read_fast_draw_trimesh_s_images(shared_dir, renderer, monkeypatch, name):
    """Quads, faces of mixed sizes, split indices and negative ones, several materials (the
    chair's one without vt), read by the fast reader, draw every method's image bit for bit
    as read by trimesh."""
    from clbump.camera import frame_sphere

    path = os.path.join(shared_dir, "meshes", name)
    assert read_simple_obj(read_obj_text(path)) is not None

    def scene_of(mesh, method):
        c, r = mesh.bounding_sphere()
        eye, target = frame_sphere(c, r, 40.0, 48, 48, direction=(0.3, 0.4, 1.0))
        return make_scene(path, size=(48, 48), method=method, camera={"eye": list(eye), "target": list(target)},
                          bump={"scale": 0.01 * r})

    for method, a, b in images_by_both_readers(renderer, monkeypatch, path, scene_of):
        assert np.all(np.isfinite(a)) and (a > 0).mean() > 0.02, method
        assert np.array_equal(a, b), method


def test_split_indices_read_fast_draw_trimesh_s_images(tmp_path, renderer, monkeypatch):
    """A mesh whose corners' v, vt and vn indices differ, read by the fast reader, draws every
    method's image bit for bit as read by trimesh: the readers list the vertices in other
    orders, and nothing downstream depends on that order."""
    from clbump import mesh as mesh_module

    torus = shapes.torus(segments=24, rings=12)
    path = tmp_path / "split.obj"
    write_split_obj(path, torus)
    obj = read_obj_text(str(path))
    ((positions, *_),) = read_simple_obj(obj)
    assert len(positions) == torus.n_vertices  # the seams' vertices split again
    assert len(obj.lines(obj.kinds["v"])) < torus.n_vertices
    with monkeypatch.context() as m:
        m.setattr(mesh_module, "read_simple_obj", lambda obj: None)
        by_trimesh = clbump.load_mesh(str(path))
    assert not np.array_equal(clbump.load_mesh(str(path)).uvs, by_trimesh.uvs)  # other orders, else this tests nothing

    def scene_of(mesh, method):
        return make_scene(str(path), size=(64, 64), method=method, camera={"eye": [0.5, 2.0, 2.5]})

    for method, a, b in images_by_both_readers(renderer, monkeypatch, str(path), scene_of):
        assert np.all(np.isfinite(a)) and (a > 0).mean() > 0.2, method
        assert np.array_equal(a, b), method
