"""Artifact format: round trip and every malformed case rejected with a message naming the problem."""

from __future__ import annotations

import dataclasses
import io
import json
import math
import pathlib
import struct
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from rt_core.artifact import (
    DEFAULT_LIMITS,
    FORMAT_VERSION,
    MATRIX_KEYS,
    MAX_MEMBERS,
    ArtifactError,
    ArtifactLimits,
    ControllerArtifact,
    artifact_sha256,
    random_artifact,
)
from rt_core.controller import Controller

#: The shipped controllers: every one must load within the default limits.
SHIPPED = sorted((pathlib.Path(__file__).resolve().parents[1] / "rt_core" / "data").glob("*.npz"))
#: Growth of the peak resident memory allowed while a bomb is refused, bytes: the review measured
#: 2.2 GB for a 1.1 MB file before the limits; refusing from the zip directory needs about 1 MB.
BOMB_PEAK_GROWTH_BYTES = 256 * 1024 * 1024
#: The whole subprocess (numpy + rt_core.artifact imported, about 32 MB here) stays below this.
BOMB_PEAK_ABS_BYTES = 512 * 1024 * 1024


@pytest.fixture
def art() -> ControllerArtifact:
    return random_artifact(6, seed=3, u_limit_V=8.0, anti_windup=True)


def _arrays(art: ControllerArtifact) -> dict:
    return dict(art.to_arrays())


def _write(path, arrays: dict) -> None:
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


def test_round_trip_preserves_everything(art, tmp_path):
    p = art.save(tmp_path / "c.npz")
    back = ControllerArtifact.load(p)
    for k in MATRIX_KEYS + ("Lw_e", "Lw_g"):
        np.testing.assert_array_equal(getattr(back, k), getattr(art, k))
    assert (back.Ts, back.F_x_min, back.F_x_max, back.gamma) == (art.Ts, art.F_x_min, art.F_x_max, art.gamma)
    assert back.meta == art.meta and back.meta["format_version"] == FORMAT_VERSION
    assert back == art  # sha256 is excluded from equality
    assert back.sha256 == artifact_sha256(p) and len(back.sha256) == 64
    assert (back.n_states, back.n_y, back.n_u) == (6, 2, 2)


def test_save_is_atomic_and_leaves_no_temporary(art, tmp_path):
    art.save(tmp_path / "c.npz")
    art.save(tmp_path / "c.npz")  # overwrite in place
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.npz"]


def test_without_anti_windup_round_trips(tmp_path):
    a = random_artifact(4, seed=1)
    back = ControllerArtifact.load(a.save(tmp_path / "a.npz"))
    assert back.Lw_e is None and back.Lw_g is None
    np.testing.assert_array_equal(back.anti_windup_at(1000.0), np.zeros((4, 2)))


def test_discrete_at_is_affine(art):
    Ad, Bd, Cd, Dd = art.discrete_at(1234.5)
    np.testing.assert_array_equal(Ad, art.Ad_e + 1234.5 * art.Ad_g)
    np.testing.assert_array_equal(Dd, art.Dd_e + 1234.5 * art.Dd_g)


def test_matrices_are_read_only(art):
    with pytest.raises(ValueError):
        art.Ad_e[0, 0] = 1.0


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda a: a.pop("Bd_g"), r"missing key\(s\) \['Bd_g'\]"),
        (lambda a: a.pop("meta"), r"missing key\(s\) \['meta'\]"),
        (lambda a: a.update(extra=np.zeros(1)), r"unknown key\(s\) \['extra'\]"),
        (lambda a: a.update(Ad_g=np.zeros((6, 5))), r"Ad_g: expected shape \(6, 6\).*got \(6, 5\)"),
        (lambda a: a.update(Cd_e=np.zeros((3, 6))), r"Cd_e: expected shape \(2, 6\).*got \(3, 6\)"),
        (lambda a: a.update(Lw_g=np.zeros((6, 3))), r"Lw_g: expected shape \(6, 2\).*got \(6, 3\)"),
        (lambda a: a.update(A_e=np.zeros(6)), r"A_e: expected a 2-D matrix \(or 3-D: one matrix per segment\), got shape \(6,\)"),
        (lambda a: a["Dd_e"].__setitem__((0, 0), np.nan), r"Dd_e: expected all entries finite, got nan at index \(0, 0\)"),
        (lambda a: a["B_g"].__setitem__((1, 0), np.inf), r"B_g: expected all entries finite, got inf"),
        (lambda a: a.update(meta=np.asarray(json.dumps({"format_version": 3}))), r"format_version'\]: expected one of \(1, 2\), got 3"),
        (lambda a: a.update(meta=np.asarray(json.dumps({}))), r"format_version'\]: expected one of \(1, 2\), got no such key"),
        (lambda a: a.update(F_x_knots=np.array([337.0, 5000.0])), r"F_x_knots: expected no knots with 2-D \(affine\) matrices"),
        (lambda a: a.update(meta=np.asarray("{not json")), r"meta: expected a JSON object string"),
        (lambda a: a.update(meta=np.asarray(json.dumps({"format_version": 1, "u_limit_V": -1}))), r"u_limit_V'\]: expected"),
        (lambda a: a.update(F_x_min=np.float64(5000.0)), r"expected 0 < F_x_min < F_x_max, got F_x_min=5000.0 N"),
        (lambda a: a.update(F_x_min=np.float64(0.0)), r"expected 0 < F_x_min < F_x_max"),
        (lambda a: a.update(Ts=np.float64(-1e-4)), r"Ts: expected > 0 s, got -0.0001"),
        (lambda a: a.update(gamma=np.float64(0.0)), r"gamma: expected > 0, got 0.0"),
        (lambda a: a.update(Ts=np.float64(np.nan)), r"Ts: expected a finite number, got nan"),
        (lambda a: a.update(Ts=np.zeros(2)), r"Ts: expected a real scalar"),
        (lambda a: a.pop("Lw_g"), r"Lw_e/Lw_g: expected both or neither"),
        (lambda a: a.update(Ad_e=np.ones((6, 6), dtype=complex)), r"Ad_e: expected a real floating-point matrix, got dtype complex128"),
    ],
)
def test_malformed_artifact_rejected_with_message(art, tmp_path, mutate, match):
    arrays = _arrays(art)
    arrays = {k: np.array(v) for k, v in arrays.items()}
    mutate(arrays)
    _write(tmp_path / "bad.npz", arrays)
    with pytest.raises(ArtifactError, match=match):
        ControllerArtifact.load(tmp_path / "bad.npz")


def test_pickled_object_array_refused(art, tmp_path):
    arrays = _arrays(art)
    arrays["meta"] = np.array([{"format_version": 1}], dtype=object)
    _write(tmp_path / "obj.npz", arrays)
    with pytest.raises(ArtifactError, match="expected plain numeric arrays.*allow_pickle"):
        ControllerArtifact.load(tmp_path / "obj.npz")


def test_truncated_file_rejected(art, tmp_path):
    data = art.save(tmp_path / "c.npz").read_bytes()
    for cut in (0, 10, len(data) // 2, len(data) - 30):
        (tmp_path / "t.npz").write_bytes(data[:cut])
        with pytest.raises(ArtifactError, match="expected a readable .npz"):
            ControllerArtifact.load(tmp_path / "t.npz")


def test_tampered_member_rejected(art, tmp_path):
    p = art.save(tmp_path / "c.npz")
    with zipfile.ZipFile(p) as zf:
        info = zf.getinfo("Ad_e.npy")
    data = bytearray(p.read_bytes())
    # flip one byte inside the stored (uncompressed) Ad_e payload: the CRC-32 check must catch it
    pos = info.header_offset + 30 + len(info.filename) + len(info.extra) + 200
    data[pos] ^= 0xFF
    (tmp_path / "x.npz").write_bytes(bytes(data))
    with pytest.raises(ArtifactError, match="expected a readable .npz.*CRC"):
        ControllerArtifact.load(tmp_path / "x.npz")


def test_not_a_zip_rejected(tmp_path):
    (tmp_path / "n.npz").write_bytes(b"this is not an artifact" * 10)
    with pytest.raises(ArtifactError, match="expected a readable .npz"):
        ControllerArtifact.load(tmp_path / "n.npz")


def test_missing_file_is_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError):
        ControllerArtifact.load(tmp_path / "none.npz")


def test_in_memory_construction_validates_and_fills_version(art):
    kw = {k: getattr(art, k) for k in MATRIX_KEYS}
    a = ControllerArtifact(**kw, Ts=2e-4, F_x_min=337.0, F_x_max=5000.0, gamma=2.0, meta={"solver": "x"})
    assert a.meta["format_version"] == FORMAT_VERSION
    with pytest.raises(ArtifactError, match="meta: expected JSON-serialisable"):
        ControllerArtifact(**kw, Ts=2e-4, F_x_min=337.0, F_x_max=5000.0, gamma=2.0, meta={"bad": object()})
    with pytest.raises(ArtifactError, match="F_x_min=6000.0 N, F_x_max=5000.0 N"):
        ControllerArtifact(**kw, Ts=2e-4, F_x_min=6000.0, F_x_max=5000.0, gamma=2.0, meta={})


def test_random_artifact_is_contractive_on_the_design_range():
    a = random_artifact(20, seed=7)
    for F in np.linspace(a.F_x_min, a.F_x_max, 9):
        assert np.linalg.norm(a.discrete_at(F)[0], 2) <= 0.95 + 1e-12  # contraction set in random_artifact


def test_segmented_artifact_round_trips_and_evaluates_its_segment(tmp_path):
    art = random_artifact(6, seed=3, n_segments=3, anti_windup=True)
    assert art.n_segments == 3 and art.Ad_e.shape == (3, 6, 6) and art.meta["format_version"] == 2
    np.testing.assert_allclose(art.knots, np.linspace(337.0, 5000.0, 4))
    back = ControllerArtifact.load(art.save(tmp_path / "seg.npz"))
    assert back == art and back.n_segments == 3
    for F in (400.0, 2000.0, 4000.0, 4999.0):
        s = art.segment_of(F)
        assert art.knots[s] <= F <= art.knots[s + 1]
        Ad, _, _, Dd = art.discrete_at(F)
        np.testing.assert_array_equal(Ad, art.Ad_e[s] + F * art.Ad_g[s])
        np.testing.assert_array_equal(Dd, art.Dd_e[s] + F * art.Dd_g[s])
        np.testing.assert_array_equal(art.anti_windup_at(F), art.Lw_e[s] + F * art.Lw_g[s])
    k1 = art.knots[1]  # continuous across a knot
    np.testing.assert_allclose(art.discrete_at(k1 - 1e-9)[0], art.discrete_at(k1)[0], atol=1e-9)


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda a: a.pop("F_x_knots"), r"F_x_knots: expected 4 knots for 3-D \(segmented\) matrices, got none"),
        (lambda a: a.update(F_x_knots=np.array([337.0, 2000.0, 5000.0])), r"F_x_knots: expected 4 knots, got shape \(3,\)"),
        (lambda a: a.update(F_x_knots=np.array([337.0, 3000.0, 2000.0, 5000.0])), r"strictly increasing"),
        (lambda a: a.update(F_x_knots=np.array([300.0, 2000.0, 3000.0, 5000.0])), r"run from F_x_min = 337.0 N"),
        (lambda a: a["Bd_e"].__setitem__((1, 0, 0), a["Bd_e"][1, 0, 0] + 0.1), r"Bd_e/Bd_g: expected the segments to agree at the knot"),
        (lambda a: a.update(Cd_g=np.zeros((2, 2, 6))), r"Cd_g: expected shape \(3, 2, 6\) \(3 segments"),
        (lambda a: a.update(meta=np.asarray(json.dumps({"format_version": 1}))), r"format_version 1 has no 'F_x_knots'"),
    ],
)
def test_malformed_segmented_artifact_rejected_with_message(tmp_path, mutate, match):
    art = random_artifact(6, seed=3, n_segments=3)
    arrays = {k: np.array(v) for k, v in art.to_arrays().items()}
    mutate(arrays)
    _write(tmp_path / "bad.npz", arrays)
    with pytest.raises(ArtifactError, match=match):
        ControllerArtifact.load(tmp_path / "bad.npz")


def test_segmented_artifact_in_memory_checks_knot_dtype_and_format_version():
    art = random_artifact(4, seed=1, n_segments=2)
    arrays = {k: v for k, v in art.to_arrays().items() if k != "meta"}
    with pytest.raises(ArtifactError, match="F_x_knots: expected real loads in N, got dtype <U"):
        ControllerArtifact(**{**arrays, "F_x_knots": np.array(["337", "2000", "5000"])}, meta={})
    with pytest.raises(ArtifactError, match="1 has no 'F_x_knots'"):
        ControllerArtifact(**arrays, meta={"format_version": 1})


# -- limits (ArtifactLimits): bounded, NaN-safe loading -------------------------------------------

def _npy(arr) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.asanyarray(arr), allow_pickle=False)
    return buf.getvalue()


def _write_zip(path, arrays: dict, compression=zipfile.ZIP_STORED, extra: dict | None = None) -> None:
    """An .npz written member by member (what np.savez does), so the test controls method and names."""
    with zipfile.ZipFile(path, "w", compression=compression) as zf:
        for k, v in arrays.items():
            zf.writestr(f"{k}.npy", _npy(v))
        for name, payload in (extra or {}).items():
            zf.writestr(name, payload)


def _zero_arrays(n: int) -> dict:
    """A valid, all-zero artifact with n states (stable: radius 0), as plain arrays."""
    shapes = {"A": (n, n), "B": (n, 2), "C": (2, n), "D": (2, 2)}
    out = {f"{m}{d}_{eg}": np.zeros(shp) for m, shp in shapes.items() for d in ("", "d") for eg in "eg"}
    out.update(Ts=np.float64(2e-4), F_x_min=np.float64(337.0), F_x_max=np.float64(5000.0), gamma=np.float64(1.0),
               meta=np.asarray(json.dumps({"format_version": 2})))
    return out


def _patch_uncompressed_size(data: bytearray, name: str, size: int) -> None:
    """Make the local header and the central directory both declare ``size`` bytes for member ``name``."""
    for sig, size_at, name_len_at, name_at in ((b"PK\x03\x04", 22, 26, 30), (b"PK\x01\x02", 24, 28, 46)):
        pos = data.find(sig)
        while pos >= 0:
            n_len = struct.unpack_from("<H", data, pos + name_len_at)[0]
            if bytes(data[pos + name_at:pos + name_at + n_len]) == name.encode():
                struct.pack_into("<I", data, pos + size_at, size)
                break
            pos = data.find(sig, pos + 1)
        else:
            raise AssertionError(f"{name}: no {sig!r} record")


@pytest.fixture(scope="module")
def bombs(tmp_path_factory) -> dict[str, pathlib.Path]:
    d = tmp_path_factory.mktemp("bombs")
    # 1. honest sizes: 4 matrices of 3000 x 3000 zeros, 288 MB unpacked, 0.28 MB on disk
    savez = d / "savez_bomb.npz"
    arrays = _zero_arrays(3000)
    with open(savez, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    # 2. a lying directory: Ad_e's deflate stream expands to 100 MiB more than its (valid, small)
    #    .npy, and both the local header and the central directory declare only the small size
    lying = d / "lying_bomb.npz"
    small = {k: np.array(v) for k, v in random_artifact(6, seed=3).to_arrays().items()}
    head = _npy(small["Ad_e"])
    with zipfile.ZipFile(lying, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for k, v in small.items():
            if k == "Ad_e":
                with zf.open("Ad_e.npy", "w") as fh:
                    fh.write(head)
                    zeros = bytes(1 << 20)
                    for _ in range(100):
                        fh.write(zeros)
            else:
                zf.writestr(f"{k}.npy", _npy(v))
    data = bytearray(lying.read_bytes())
    _patch_uncompressed_size(data, "Ad_e.npy", len(head))
    lying.write_bytes(bytes(data))
    return {"savez": savez, "lying": lying}


# Peak resident memory in KiB. ru_maxrss is the classic figure, but Linux keeps it across fork + exec,
# so a child of the (large) pytest process starts with the parent's peak and would hide any growth;
# VmHWM is the high-water mark of the child's own address space, new at exec.
_PEAK_SCRIPT = """
import json, resource, sys
def peak_kib():
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]), "VmHWM"
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, "ru_maxrss"
from rt_core.artifact import ArtifactError, ControllerArtifact
base, source = peak_kib()
out = []
for path in sys.argv[1:]:
    try:
        ControllerArtifact.load(path)
        out.append("loaded")
    except ArtifactError as exc:
        out.append(str(exc))
peak, _ = peak_kib()
print(json.dumps({"baseline_kib": base, "peak_kib": peak, "source": source, "results": out}))
"""


def test_zip_bombs_refused_before_decompressing_with_bounded_memory(bombs):
    """The review's finding: a small compressed file of zeros decompressed to GBs. Refused from the zip
    directory (honest sizes) or by the capped, CRC-checked read (a lying directory), in a fresh process
    whose peak resident memory (after importing rt_core.artifact, then after both loads) barely grows."""
    proc = subprocess.run([sys.executable, "-c", _PEAK_SCRIPT, str(bombs["savez"]), str(bombs["lying"])],
                          capture_output=True, text=True, timeout=120, check=True)
    rep = json.loads(proc.stdout)
    savez_msg, lying_msg = rep["results"]
    assert "savez_bomb.npz" in savez_msg
    assert "A_e: declares 72000128 bytes unpacked; expected at most 67108864 (ArtifactLimits.max_unpacked_bytes)" in savez_msg
    assert "lying_bomb.npz" in lying_msg and "expected a readable .npz" in lying_msg and "CRC" in lying_msg
    growth = (rep["peak_kib"] - rep["baseline_kib"]) * 1024
    assert growth < BOMB_PEAK_GROWTH_BYTES, rep
    assert rep["peak_kib"] * 1024 < BOMB_PEAK_ABS_BYTES, rep


def test_zip_bomb_sum_of_members_refused(tmp_path):
    arrays = _zero_arrays(1000)  # 8 MB per n x n matrix, 32 MB in all: refused under a 16 MiB bound
    _write(tmp_path / "b.npz", arrays)
    lim = dataclasses.replace(DEFAULT_LIMITS, max_unpacked_bytes=16 << 20)
    with pytest.raises(ArtifactError, match=r"b\.npz: the members declare \d+ bytes unpacked in all; expected at most "
                                            r"16777216 \(ArtifactLimits\.max_unpacked_bytes\)"):
        ControllerArtifact.load(tmp_path / "b.npz", limits=lim)


def test_header_that_disagrees_with_the_directory_refused(art, tmp_path):
    """A .npy header that claims a 3000 x 3000 matrix in a member the directory says is small."""
    arrays = {k: np.array(v) for k, v in _arrays(art).items()}
    fake = bytearray(_npy(np.zeros((6, 6))))
    fake[:128] = _npy(np.zeros((3000, 3000)))[:128]  # same header length (128), other shape
    _write_zip(tmp_path / "h.npz", {k: v for k, v in arrays.items() if k != "Ad_e"}, extra={"Ad_e.npy": bytes(fake)})
    with pytest.raises(ArtifactError, match=r"h\.npz: Ad_e: the zip directory declares 416 bytes, the \.npy header "
                                            r"128 \+ 72000000 \(shape \(3000, 3000\).*expected them to agree"):
        ControllerArtifact.load(tmp_path / "h.npz")


def test_file_size_refused_before_reading(art, tmp_path):
    p = art.save(tmp_path / "c.npz")
    size = p.stat().st_size
    lim = dataclasses.replace(DEFAULT_LIMITS, max_file_bytes=size - 1)
    with pytest.raises(ArtifactError, match=rf"c\.npz: file size {size} bytes; expected at most {size - 1} "
                                            r"\(ArtifactLimits\.max_file_bytes\)"):
        ControllerArtifact.load(p, limits=lim)
    assert ControllerArtifact.load(p, limits=dataclasses.replace(DEFAULT_LIMITS, max_file_bytes=size)) == art


def test_zip_structure_refused_member_count_method_duplicates(art, tmp_path):
    arrays = {k: np.array(v) for k, v in _arrays(art).items()}
    extra = {f"x{i}.npy": b"" for i in range(MAX_MEMBERS + 1 - len(arrays))}
    _write_zip(tmp_path / "many.npz", arrays, extra=extra)
    with pytest.raises(ArtifactError, match=rf"{MAX_MEMBERS + 1} zip members; expected at most {MAX_MEMBERS}"):
        ControllerArtifact.load(tmp_path / "many.npz")
    _write_zip(tmp_path / "bz.npz", arrays, compression=zipfile.ZIP_BZIP2)
    with pytest.raises(ArtifactError, match=r"bz\.npz: \w+: zip compression method 12; expected 0 \(stored\) or "
                                            r"8 \(deflated\)"):
        ControllerArtifact.load(tmp_path / "bz.npz")
    with pytest.warns(UserWarning, match="Duplicate name"):
        _write_zip(tmp_path / "dup.npz", arrays, extra={"Ad_e.npy": _npy(arrays["Ad_e"])})
    with pytest.raises(ArtifactError, match=r"zip member 'Ad_e\.npy' appears twice; expected one member per key"):
        ControllerArtifact.load(tmp_path / "dup.npz")


def test_zip_directory_bounded_from_its_end_record(art, tmp_path):
    """zipfile parses the whole central directory on open (700 000 empty entries: 440 MiB): its size is
    bounded from the end record first, also when a ZIP64 record claims more than the plain one."""
    arrays = {k: np.array(v) for k, v in _arrays(art).items()}
    p = tmp_path / "cd.npz"
    with zipfile.ZipFile(p, "w") as zf:
        for k, v in arrays.items():
            info = zipfile.ZipInfo(f"{k}.npy")
            info.comment = b"x" * 30_000 if k == "A_e" else b""  # a 31 KB directory: over 24 x 1 KiB
            zf.writestr(info, _npy(v))
    with pytest.raises(ArtifactError, match=rf"cd\.npz: a zip central directory of \d+ bytes; expected at most "
                                            rf"{1024 * MAX_MEMBERS} \({MAX_MEMBERS} members of up to 1 KiB\)"):
        ControllerArtifact.load(p, limits=DEFAULT_LIMITS)
    # a ZIP64 record (and its locator) before an honest end record, claiming a million entries
    good = art.save(tmp_path / "good.npz").read_bytes()
    end = good.rfind(b"PK\x05\x06")
    rec = struct.pack("<4sQHHIIQQQQ", b"PK\x06\x06", 44, 45, 45, 0, 0, 10**6, 10**6, 50 * 10**6, 0)
    locator = struct.pack("<4sIQI", b"PK\x06\x07", 0, end, 1)
    (tmp_path / "z64.npz").write_bytes(good[:end] + rec + locator + good[end:])
    with pytest.raises(ArtifactError, match=rf"z64\.npz: 1000000 zip members; expected at most {MAX_MEMBERS}"):
        ControllerArtifact.load(tmp_path / "z64.npz")


def test_state_count_refused_from_the_header_without_reading_the_arrays(tmp_path):
    """257 states: refused from the .npy headers. Proof that no array was read: the payload of A_e is
    corrupted, and a read to its end would raise the CRC error instead (as it does with a larger bound)."""
    p = tmp_path / "big.npz"
    _write(p, _zero_arrays(257))
    with zipfile.ZipFile(p) as zf:
        info = zf.getinfo("A_e.npy")
    data = bytearray(p.read_bytes())
    data[info.header_offset + 30 + len(info.filename) + len(info.extra) + 1000] ^= 0xFF  # inside the data
    p.write_bytes(bytes(data))
    with pytest.raises(ArtifactError, match=r"big\.npz: A_e: shape \(257, 257\) is 257 states; expected at most 256 "
                                            r"\(ArtifactLimits\.max_states\)"):
        ControllerArtifact.load(p)
    with pytest.raises(ArtifactError, match="CRC"):
        ControllerArtifact.load(p, limits=dataclasses.replace(DEFAULT_LIMITS, max_states=257))


def test_segment_count_refused_from_the_header(tmp_path):
    art = random_artifact(2, seed=1, n_segments=4)
    p = art.save(tmp_path / "seg.npz")
    with pytest.raises(ArtifactError, match=r"A_e: shape \(4, 2, 2\) is 4 segments; expected at most 3 "
                                            r"\(ArtifactLimits\.max_segments\)"):
        ControllerArtifact.load(p, limits=dataclasses.replace(DEFAULT_LIMITS, max_segments=3))


@pytest.mark.parametrize(
    "mutate, match",
    [
        # the review's 1e307: finite, so the old finiteness check passed it
        (lambda a: a["Ad_g"].__setitem__((0, 0), 1e307),
         r"Ad_g has an entry of 1e\+307 at index \(0, 0\); expected \|entry\| <= 1e\+09 \(ArtifactLimits\.max_entry_abs\)"),
        (lambda a: a["A_e"].__setitem__((2, 3), -2e9),
         r"A_e has an entry of -2e\+09 at index \(2, 3\); expected \|entry\| <= 1e\+09"),
        (lambda a: a["Lw_g"].__setitem__((1, 1), 5e10), r"Lw_g has an entry of 5e\+10.*ArtifactLimits\.max_entry_abs"),
        # entries within the bound whose schedule M_e + F_x M_g is not (F_x up to 5000 N)
        (lambda a: a["B_g"].__setitem__((0, 0), 1e6),
         r"B_e \+ F_x B_g at F_x = 5000 N \(segment 0\) has an entry of 5e\+09.*expected \|entry\| <= 1e\+09"),
        (lambda a: a["A_g"].__setitem__((0, 1), np.nan), r"A_g: expected all entries finite, got nan at index \(0, 1\)"),
        (lambda a: a.update(Ts=np.float64(3600.0)),
         r"Ts: 3600 s; expected 1e-06 s <= Ts <= 1 s \(ArtifactLimits\.Ts_range_s\)"),
        (lambda a: a.update(Ts=np.float64(1e-12)), r"Ts: 1e-12 s; expected 1e-06 s <= Ts <= 1 s \(ArtifactLimits\.Ts_range_s\)"),
        (lambda a: a.update(meta=np.asarray(json.dumps({"format_version": 2, "u_limit_V": 1e6}))),
         r"meta\['u_limit_V'\]: 1e\+06 V; expected 0 V < u_limit_V <= 1000 V \(ArtifactLimits\.max_u_limit_V\)"),
        (lambda a: a.update(Ad_e=10.0 * np.eye(6), Ad_g=np.zeros((6, 6))),
         r"Ad_e \+ F_x Ad_g at F_x = 337 N \(segment 0\) has spectral radius 10(\.\d+)? per sample; expected <= 1\.5 "
         r"\(ArtifactLimits\.max_spectral_radius\)"),
        # a stable Ad whose saturated loop Ad - Lw Cd is not
        (lambda a: a.update(Lw_e=a["Lw_e"] * 1e4),
         r"Ad - Lw Cd \(anti-windup\) at F_x = 337 N \(segment 0\) has spectral radius [\d.]+ per sample; "
         r"expected <= 1\.5 \(ArtifactLimits\.max_spectral_radius\)"),
    ],
)
def test_limits_refuse_with_file_key_value_and_bound(art, tmp_path, mutate, match):
    arrays = {k: np.array(v) for k, v in _arrays(art).items()}
    mutate(arrays)
    _write(tmp_path / "lim.npz", arrays)
    with pytest.raises(ArtifactError, match=r"lim\.npz: " + match):
        ControllerArtifact.load(tmp_path / "lim.npz")


def test_huge_segmented_entries_named_as_such_not_as_a_nan_jump(tmp_path):
    """1e307 in every segment: each side of a knot overflows to inf, inf - inf is NaN, and the old
    ``jump > tol`` was False for NaN. On load the magnitude is named; in memory the NaN jump is refused."""
    art = random_artifact(4, seed=2, n_segments=3)
    arrays = {k: np.array(v) for k, v in art.to_arrays().items()}
    arrays["Cd_g"][:] = 1e307
    _write(tmp_path / "seg.npz", arrays)
    with pytest.raises(ArtifactError, match=r"seg\.npz: Cd_g has an entry of 1e\+307 at index \(0, 0, 0\); "
                                            r"expected \|entry\| <= 1e\+09"):
        ControllerArtifact.load(tmp_path / "seg.npz")
    arrays.pop("meta")
    with pytest.raises(ArtifactError, match=r"Cd_e/Cd_g: expected the segments to agree at the knot.*got a jump of nan"):
        ControllerArtifact(**arrays, meta={})


def test_in_memory_construction_refuses_an_overflowing_schedule_and_check_limits_applies_the_rest(art):
    fields = {k: getattr(art, k) for k in art.__dataclass_fields__ if k != "sha256"}
    with pytest.raises(ArtifactError, match=r"Bd_e/Bd_g: expected a finite schedule Bd_e \+ F_x Bd_g, got inf.*"
                                            r"F_x = 337\.0 N \(segment 0\): the product overflows"):
        ControllerArtifact(**{**fields, "Bd_g": np.full(art.Bd_g.shape, 1e307)})
    # in memory, a finite, representable schedule is accepted (the kernel's own overflow guard is tested
    # with one); the limits are the loader's, and check_limits applies them on demand
    big = ControllerArtifact(**{**fields, "Ad_e": np.full(art.Ad_e.shape, 1e300), "Ad_g": np.zeros(art.Ad_g.shape)})
    with pytest.raises(ArtifactError, match=r"Ad_e has an entry of 1e\+300.*ArtifactLimits\.max_entry_abs"):
        big.check_limits()
    art.check_limits(DEFAULT_LIMITS)
    with pytest.raises(ArtifactError, match=r"A_e: 6 states.*expected at most 5 \(ArtifactLimits\.max_states\)"):
        art.check_limits(dataclasses.replace(DEFAULT_LIMITS, max_states=5))


def test_limits_can_be_switched_off_with_inf_but_nan_is_still_refused(art, tmp_path):
    arrays = {k: np.array(v) for k, v in _arrays(art).items()}
    arrays["Ad_e"] = 10.0 * np.eye(6)
    arrays["Ad_g"] = np.zeros((6, 6))
    _write(tmp_path / "u.npz", arrays)
    off = dataclasses.replace(DEFAULT_LIMITS, max_spectral_radius=math.inf)
    assert ControllerArtifact.load(tmp_path / "u.npz", limits=off).n_states == 6
    arrays["Ad_e"][0, 0] = np.nan
    _write(tmp_path / "u.npz", arrays)
    with pytest.raises(ArtifactError, match=r"Ad_e: expected all entries finite, got nan"):
        ControllerArtifact.load(tmp_path / "u.npz", limits=dataclasses.replace(off, max_entry_abs=math.inf))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_artifacts_load_within_the_default_limits(path):
    art = ControllerArtifact.load(path)
    assert art.n_states <= DEFAULT_LIMITS.max_states and art.sha256 == artifact_sha256(path)
    ctrl = Controller.from_artifact(path, limits=DEFAULT_LIMITS)
    assert ctrl.artifact == art


def test_shipped_artifacts_found():
    assert {p.name for p in SHIPPED} >= {"controller_default.npz", "controller_quadratic.npz"}


def test_controller_from_artifact_passes_the_limits_through(art, tmp_path):
    p = art.save(tmp_path / "c.npz")
    with pytest.raises(ArtifactError, match=r"u_limit_V'\]: 8 V; expected 0 V < u_limit_V <= 5 V"):
        Controller.from_artifact(p, limits=dataclasses.replace(DEFAULT_LIMITS, max_u_limit_V=5.0))
    assert Controller.from_artifact(p, 3.0).u_limit_V == 3.0  # positional API unchanged


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"max_states": 0}, r"ArtifactLimits\.max_states: expected an integer >= 1, got 0"),
        ({"max_file_bytes": 1.5}, r"ArtifactLimits\.max_file_bytes: expected an integer >= 1, got 1\.5"),
        ({"max_entry_abs": float("nan")}, r"ArtifactLimits\.max_entry_abs: expected a number > 0 \(inf: no bound\), got nan"),
        ({"max_u_limit_V": -1.0}, r"ArtifactLimits\.max_u_limit_V: expected a number > 0"),
        ({"Ts_range_s": (1.0, 1e-6)}, r"ArtifactLimits\.Ts_range_s: expected finite 0 < min <= max in s"),
        ({"Ts_range_s": 2e-4}, r"ArtifactLimits\.Ts_range_s: expected \(min, max\) in s, got 0\.0002"),
    ],
)
def test_artifact_limits_validate_their_fields(kw, match):
    with pytest.raises(ValueError, match=match):
        ArtifactLimits(**kw)


def test_load_refuses_a_limits_of_the_wrong_type(art, tmp_path):
    p = art.save(tmp_path / "c.npz")
    with pytest.raises(TypeError, match="limits: expected an ArtifactLimits, got dict"):
        ControllerArtifact.load(p, limits={"max_states": 3})


#: python-control's evaluation of C (sI - A)^-1 B + D against ours (np.linalg.solve on the same matrices):
#: round-off of two LU solves of a well-conditioned 6-state system, relative to the response's size
TO_CONTROL_RTOL = 1e-10
#: python-control's poles are numpy's eigvals of the same A (same LAPACK call): round-off only
POLE_RTOL = 1e-12


def _response(A, B, C, D, s: complex) -> np.ndarray:
    return C @ np.linalg.solve(s * np.eye(A.shape[0]) - A, B) + D


@pytest.mark.parametrize("segments", [1, 3])
def test_to_control_is_the_frozen_controller(segments):
    control = pytest.importorskip("control")
    art = random_artifact(6, seed=3, n_segments=segments, anti_windup=True)
    w = 2 * np.pi * 120.0  # rad/s
    for F in (337.0, 2000.0, 5000.0):
        sys_c = art.to_control(F)
        assert isinstance(sys_c, control.StateSpace) and sys_c.isctime(strict=True)
        assert sys_c.input_labels == ["y[0]", "y[1]"] and sys_c.output_labels == ["u[0]", "u[1]"]
        Kc = art.continuous_at(F)
        want = _response(*Kc, 1j * w)
        np.testing.assert_allclose(sys_c(1j * w), want, rtol=0, atol=TO_CONTROL_RTOL * np.abs(want).max())
        np.testing.assert_allclose(np.sort_complex(sys_c.poles()), np.sort_complex(np.linalg.eigvals(Kc[0])),
                                   rtol=POLE_RTOL, atol=0)
        sys_d = art.to_control(F, discrete=True)
        assert sys_d.dt == art.Ts and sys_d.isdtime(strict=True)
        Kd = art.discrete_at(F)
        z = np.exp(1j * w * art.Ts)
        want = _response(*Kd, z)
        np.testing.assert_allclose(sys_d(z), want, rtol=0, atol=TO_CONTROL_RTOL * np.abs(want).max())
        np.testing.assert_allclose(np.sort_complex(sys_d.poles()), np.sort_complex(np.linalg.eigvals(Kd[0])),
                                   rtol=POLE_RTOL, atol=0)


def test_to_control_outside_the_range_extrapolates_like_continuous_at():
    pytest.importorskip("control")
    art = random_artifact(4, seed=2, n_segments=2)
    for F in (100.0, 6000.0):
        for got, want in zip((art.to_control(F).A, art.to_control(F, discrete=True).A),
                             (art.continuous_at(F)[0], art.discrete_at(F)[0])):
            np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("F", [math.nan, math.inf, -math.inf])
def test_to_control_refuses_a_non_finite_load(F):
    art = random_artifact(4, seed=2)
    with pytest.raises(ValueError, match=r"F_x: expected a finite load in N \(design range \[F_x_min, F_x_max\] = "
                                         r"\[337, 5000\] N\), got (nan|inf|-inf)"):
        art.to_control(F)


def test_to_control_without_python_control_says_what_is_missing(monkeypatch):
    monkeypatch.setitem(sys.modules, "control", None)  # `import control` now raises ImportError
    with pytest.raises(ImportError, match=r"ControllerArtifact\.to_control needs python-control \(pip install "
                                          r"control\)"):
        random_artifact(4, seed=2).to_control(1000.0)
