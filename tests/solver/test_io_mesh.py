import struct
from pathlib import Path

import numpy as np
import pytest

from addon.solver.io_mesh import read_mesh, triangulate

MODELS = Path(__file__).resolve().parents[3] / "shared" / "models"


def test_fan_triangulation_of_quads_and_ngons():
    faces = triangulate([[0, 1, 2, 3], [4, 5, 6], [7, 8, 9, 10, 11]])
    np.testing.assert_array_equal(faces, [[0, 1, 2], [0, 2, 3], [4, 5, 6], [7, 8, 9], [7, 9, 10], [7, 10, 11]])


def test_obj_with_texture_indices_and_negative_indices(tmp_path):
    path = tmp_path / "quad.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/1 4/1\nf -4 -3 -2\n")
    v, f = read_mesh(path)
    assert v.shape == (4, 3)
    np.testing.assert_array_equal(f, [[0, 1, 2], [0, 2, 3], [0, 1, 2]])


@pytest.mark.parametrize("binary", [False, True])
def test_ply_ascii_and_binary(tmp_path, binary):
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=np.float32)
    header = (
        f"ply\nformat {'binary_little_endian' if binary else 'ascii'} 1.0\nelement vertex 4\n"
        "property float x\nproperty float y\nproperty float z\nelement face 2\n"
        "property list uchar int vertex_indices\nend_header\n"
    )
    path = tmp_path / "m.ply"
    if binary:
        body = verts.tobytes() + struct.pack("<B3i", 3, 0, 1, 2) + struct.pack("<B4i", 4, 0, 2, 3, 1)
        path.write_bytes(header.encode() + body)
    else:
        path.write_text(header + "0 0 0\n1 0 0\n1 1 0\n0 1 0\n3 0 1 2\n4 0 2 3 1\n")
    v, f = read_mesh(path)
    np.testing.assert_array_equal(v, verts)
    np.testing.assert_array_equal(f, [[0, 1, 2], [0, 2, 3], [0, 3, 1]])


@pytest.mark.skipif(not MODELS.is_dir(), reason="the shared test models (../shared/models) are not on this machine")
@pytest.mark.parametrize(
    ("name", "faces"),
    [
        ("horse.ply", 96966),
        ("stanford-bunny.obj", 69451),
        ("cheburashka.obj", 13334),
        ("spot.obj", 5856),
        ("woody.obj", 1267),
    ],
)
def test_shared_models_read_with_their_face_counts(name, faces):
    v, f = read_mesh(MODELS / name)
    assert f.shape == (faces, 3)
    assert f.min() == 0 and f.max() < len(v)
    assert np.all(np.isfinite(v))
