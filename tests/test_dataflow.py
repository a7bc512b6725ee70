"""dataflow.yaml validation: the shipped file loads; unknown keys and impossible graphs are named."""
import copy

import pytest
import yaml

from launcher.dataflow import DataflowError, load_dataflow, parse_dataflow
from launcher.graph import DEFAULT_DATAFLOW


@pytest.fixture
def doc():
    return yaml.safe_load(DEFAULT_DATAFLOW.read_text())


def test_shipped_dataflow_loads_with_replicas_and_queues():
    flow = load_dataflow(DEFAULT_DATAFLOW)
    assert [n.stage for n in flow.nodes] == ["source", "extraction", "matching", "clustering", "coarse",
                                             "merging", "fine", "filtering", "sink"]
    assert flow.node("coarse").replicas == 2 and flow.node("source").queue_policy == "backpressure"
    assert flow.listen.startswith("tcp/127.0.0.1:") and flow.prefix == "moped/"
    assert flow.shared_memory == "buffers"  # stages.shared_memory's default


def test_shared_memory_mode_is_read_from_the_zenoh_section(doc):
    for mode in ("buffers", "zenoh", "off"):
        doc["zenoh"]["shared_memory"] = mode
        assert parse_dataflow(doc, "flow.yaml").shared_memory == mode


def node(doc, node_id):
    return next(n for n in doc["nodes"] if n["id"] == node_id)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.update(colour="red"), "unknown key 'colour'"),
    (lambda d: d["zenoh"].update(lisen="x"), "zenoh: unknown key 'lisen'"),
    (lambda d: d["zenoh"].update(shared_memory="yes"), "zenoh: 'shared_memory': 'yes' is not one of buffers, zenoh, off"),
    (lambda d: d["zenoh"].update(shared_memory=True), "zenoh: 'shared_memory' must be a string"),
    (lambda d: node(d, "matching").update(replica=2), r"nodes\[2\] \(matching\): unknown key 'replica'"),
    (lambda d: node(d, "matching")["inputs"].update(features="extractor/features"),
     "matching.inputs.features: 'extractor/features' is produced by no node"),
    (lambda d: node(d, "extraction")["inputs"].update(loop="matching/matches"), "cycle"),
    (lambda d: node(d, "clustering").update(replicas=2), "'replicas' > 1 only for"),
    (lambda d: node(d, "source").update(queue_policy="newest"), "'queue_policy' must be one of"),
    (lambda d: d["nodes"].remove(node(d, "fine")), "fine"),
    (lambda d: node(d, "filtering")["inputs"].update(hypotheses="coarse/hypotheses"),
     "filtering.inputs.hypotheses must come from the fine stage"),
])
def test_bad_dataflows_are_rejected_naming_the_key(doc, edit, message):
    bad = copy.deepcopy(doc)
    edit(bad)
    with pytest.raises(DataflowError, match=message) as info:
        parse_dataflow(bad, "flow.yaml")
    assert "\n" not in str(info.value) and str(info.value).startswith("flow.yaml")


def test_unreadable_yaml_is_named(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("nodes: [ {id: source\n")
    with pytest.raises(DataflowError, match="broken.yaml: not valid YAML"):
        load_dataflow(path)
