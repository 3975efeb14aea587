"""Recovery of damaged MCAP files into valid, indexed ones, read back with the ``mcap`` reader."""

from __future__ import annotations

import json
import random
import threading
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from service.recording.channels import METADATA_RECOVERY
from service.recording.mcap_recovery import RecoveryError, is_complete, recover, recovered_path

MESSAGES = 400


def write_source(path: Path, *, chunked: bool = True, compression: CompressionType = CompressionType.ZSTD) -> None:
    """A real MCAP file with many small chunks, two channels, metadata and an attachment."""
    with path.open("wb") as stream:
        writer = Writer(stream, chunk_size=2048, compression=compression, use_chunking=chunked)
        writer.start(profile="", library="test")
        schema = writer.register_schema("test.Count", "jsonschema", b'{"type": "object"}')
        even = writer.register_channel("/even", "json", schema)
        odd = writer.register_channel("/odd", "json", schema)
        writer.add_metadata("neurotrack.config", {"source": "test"})
        for i in range(MESSAGES):
            data = json.dumps({"i": i, "pad": "x" * (i % 50)}).encode()
            writer.add_message(odd if i % 2 else even, log_time=1_000 + i, data=data, publish_time=1_000 + i,
                               sequence=i)
            if i == MESSAGES // 2:
                writer.add_attachment(5, 6, "note.txt", "text/plain", b"hello")
        writer.finish()  # type: ignore[no-untyped-call]


def read_indices(path: Path) -> list[int]:
    assert is_complete(path)
    with path.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.chunk_indexes or summary.statistics.message_count == 0, "the output is indexed"
        indices = [json.loads(m.data)["i"] for _, _, m in reader.iter_messages(log_time_order=False)]
        assert summary.statistics.message_count == len(indices)
    return indices


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    path = tmp_path_factory.mktemp("src") / "complete.mcap"
    write_source(path)
    return path.read_bytes()


def test_a_complete_file_is_recovered_whole(tmp_path: Path, source: bytes) -> None:
    path = tmp_path / "run.mcap"
    path.write_bytes(source)
    report = recover(path, tmp_path / "out.mcap")
    assert read_indices(tmp_path / "out.mcap") == list(range(MESSAGES))
    assert report.messages == MESSAGES and report.channels == 2 and report.schemas == 1
    assert report.truncated_bytes == 0 and report.damage == ""
    assert report.topics == ("/even", "/odd") and report.attachments == 1 and report.metadata == 1


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_truncated_file_keeps_every_complete_chunk_in_order(tmp_path: Path, source: bytes, seed: int) -> None:
    rng = random.Random(seed)
    cuts = sorted(rng.sample(range(300, len(source)), 25))
    path, out = tmp_path / "cut.mcap", tmp_path / "cut.recovered.mcap"
    previous = 0
    for cut in cuts:
        path.write_bytes(source[:cut])
        assert not is_complete(path)
        report = recover(path, out)
        indices = read_indices(out)
        assert indices == list(range(len(indices))), f"cut at {cut}: not a prefix"
        assert len(indices) >= previous, "a longer file never gives fewer messages"
        previous = len(indices)
        assert report.messages == len(indices)
        assert 0 <= report.truncated_bytes < cut and report.source_bytes == cut
        assert path.read_bytes() == source[:cut], "the source is left untouched"
        with out.open("rb") as stream:
            meta = {m.name: m.metadata for m in make_reader(stream).iter_metadata()}
        assert meta[METADATA_RECOVERY]["truncated_bytes"] == str(report.truncated_bytes)
        assert meta["neurotrack.config"] == {"source": "test"}
    assert previous > MESSAGES // 2, "late cuts keep most of the data"


def test_every_cut_of_an_unchunked_file_recovers_the_messages_before_it(tmp_path: Path) -> None:
    full = tmp_path / "flat.mcap"
    write_source(full, chunked=False, compression=CompressionType.NONE)
    data = full.read_bytes()
    path, out = tmp_path / "cut.mcap", tmp_path / "out.mcap"
    counts = []
    for cut in range(200, len(data), 97):
        path.write_bytes(data[:cut])
        recover(path, out)
        indices = read_indices(out)
        assert indices == list(range(len(indices)))
        counts.append(len(indices))
    assert counts == sorted(counts) and counts[-1] >= MESSAGES - 2


def test_a_damaged_chunk_ends_the_recovery_there(tmp_path: Path, source: bytes) -> None:
    damaged = bytearray(source)
    # a byte in the middle of the data section: inside some chunk's compressed data
    position = len(source) // 3
    damaged[position] ^= 0xFF
    path = tmp_path / "bitflip.mcap"
    path.write_bytes(bytes(damaged))
    report = recover(path, tmp_path / "out.mcap")
    indices = read_indices(tmp_path / "out.mcap")
    assert indices == list(range(len(indices)))
    assert 0 < len(indices) < MESSAGES
    assert "offset" in report.damage and report.truncated_bytes > 0


@pytest.mark.parametrize(("content", "what"), [
    (b"", "empty"),
    (b"\x89MCA", "shorter than the magic"),
    (b"PK\x03\x04 this is a zip file, not MCAP", "starts with"),
])
def test_a_file_that_is_not_mcap_is_refused_by_name(tmp_path: Path, content: bytes, what: str) -> None:
    path = tmp_path / "notes.mcap"
    path.write_bytes(content)
    with pytest.raises(RecoveryError, match=rf"notes\.mcap: not an MCAP file \(bad magic: .*{what}"):
        recover(path, tmp_path / "out.mcap")
    assert not is_complete(path)
    assert not list(tmp_path.glob("out.mcap*")), "nothing is left behind"


def test_a_file_cut_inside_its_header_is_damaged_beyond_recovery(tmp_path: Path, source: bytes) -> None:
    path = tmp_path / "stub.mcap"
    path.write_bytes(source[:12])
    with pytest.raises(RecoveryError, match=r"stub\.mcap: damaged beyond recovery: no complete MCAP header"):
        recover(path, tmp_path / "out.mcap")
    assert not list(tmp_path.glob("out.mcap*"))


def test_is_complete(tmp_path: Path, source: bytes) -> None:
    path = tmp_path / "x.mcap"
    path.write_bytes(source)
    assert is_complete(path)
    path.write_bytes(source[:-1])
    assert not is_complete(path)
    path.write_bytes(source[:-40] + source[-8:])  # footer gone, closing magic kept
    assert not is_complete(path)
    path.write_bytes(b"")
    assert not is_complete(path)
    assert not is_complete(tmp_path / "missing.mcap")


def test_recovery_interrupted_by_stop_writes_nothing(tmp_path: Path, source: bytes) -> None:
    path = tmp_path / "x.mcap"
    path.write_bytes(source[: len(source) // 2])
    stop = threading.Event()
    stop.set()
    with pytest.raises(RecoveryError, match="interrupted"):
        recover(path, tmp_path / "out.mcap", stop=stop)
    assert not list(tmp_path.glob("out.mcap*"))


def test_recovered_path() -> None:
    assert recovered_path(Path("/l/neurotrack-20261212T182233Z-000.mcap")) == \
        Path("/l/neurotrack-20261212T182233Z-000.recovered.mcap")


def test_the_recover_verb(tmp_path: Path, source: bytes) -> None:
    import io

    from service.recording.mcap_recovery import main_recover

    crashed, complete, bogus = tmp_path / "a.mcap", tmp_path / "b.mcap", tmp_path / "c.mcap"
    crashed.write_bytes(source[: len(source) // 2])
    complete.write_bytes(source)
    bogus.write_bytes(b"nope")
    out, err = io.StringIO(), io.StringIO()
    code = main_recover([crashed, complete, bogus, tmp_path / "d.mcap"], stdout=out, stderr=err)
    assert code == 2
    assert is_complete(tmp_path / "a.recovered.mcap") and crashed.exists()
    assert "b.mcap: complete, nothing to recover" in out.getvalue()
    assert "c.mcap: not an MCAP file" in err.getvalue() and "d.mcap: no such file" in err.getvalue()
    assert not (tmp_path / "b.recovered.mcap").exists()
