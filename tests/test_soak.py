"""The soak benchmark's core (bench/bench_soak.py), short: real graph, frames published with a bounded window.

Correctness only (never time or memory): every frame completes, none is dropped, each repeated image gets
identical detections, and those equal the in-process pipeline's.
"""
from bench.bench_soak import soak, soak_images
from launcher.dataflow import load_dataflow
from launcher.demo import ensure_demo
from launcher.graph import DEFAULT_DATAFLOW
from test_graph import assert_same, in_process


def test_soak_core_completes_every_frame_with_identical_detections_per_repeated_image(tmp_path):
    images, camera = soak_images(tmp_path, 0.75)  # at 0.5 one frame's card13 (79 px) is mirror-ambiguous (README)
    models = ensure_demo().models
    result = soak(30, images, camera, models, window=4, warmup=10, sample_every=10, report_every=1000)
    assert result.exit_code == 0, "\n".join(result.stderr)
    assert (result.sent, result.completed, result.dropped, result.printed) == (30, 30, [], 30)
    assert result.mismatched == [] and result.printed_mismatched == []
    assert set(result.objects.values()) == {3}  # every image: the three cards
    assert_same([result.first_printed[str(p)] for p in images], in_process(models, camera, images))
    # RSS was sampled for the launcher and every stage process (what the benchmark reports), the source
    # (which relays the frames from outside) included
    stages = sum(n.replicas for n in load_dataflow(DEFAULT_DATAFLOW).nodes)
    assert len(result.samples[-1][1]) == 1 + stages and all(result.samples[-1][1].values())
