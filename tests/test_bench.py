"""mcd bench on the fixture: metrics, report and the Rerun view of the figures' sequence."""
import pytest
from rerun.chunk import RrdReader

from mcd.io import write_dataset_manifest, write_sequence
from tests.fixtures import seated_sequence
from validation.bench import run_bench


@pytest.mark.slow
def test_bench_writes_the_report_and_links_the_view_of_its_figures_sequence(tmp_path):
    data = tmp_path / "data"
    seq = seated_sequence(T=2)
    write_sequence(data, seq)
    write_dataset_manifest(data, config={"fixture": "seated"}, seed=0)
    run = run_bench(tmp_path / "out", data=data, methods=["smplifyx"], progress=False)
    assert not run.failures
    text = run.report_path.read_text()
    assert "[`view.rrd`](view.rrd)" in text and seq.name in text
    reader = RrdReader(tmp_path / "out" / "view.rrd")
    (store,) = reader.recordings()
    frames = set()
    for chunk in reader.stream(store=store):
        if (chunk.entity_path.lstrip("/") == f"{seq.name}/world/methods/smplifyx/body"
                and "frame" in chunk.timeline_names):
            frames.update(chunk.to_record_batch().column("frame").to_pylist())
    assert frames == {0, 1}
