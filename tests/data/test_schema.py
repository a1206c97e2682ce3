"""Feature schema: what a frame must look like, and how the schema is stored and extended."""
import json

import numpy as np
import pytest

from ultrahit.data import DEFAULT_SCHEMA, NO_ACTION, DatasetSchema, Feature, SchemaError, ultrasound_schema
from ultrahit.data.schema import STANDARD_FEATURES, STATE_NAMES


def good_frame(schema=DEFAULT_SCHEMA):
    h, w, _ = schema.features["observation.images.ultrasound"].shape
    return {
        "observation.images.ultrasound": np.zeros((h, w, 1), np.uint8),
        "observation.state": np.zeros(13, np.float32),
        "action": 3,
        "label.stage": 1,
        "label.gate": 0,
        "label.stop": 0,
        "label.distances": np.zeros(6, np.float32),
        "label.view_scores": np.array([0.5, np.nan], np.float32),
    }


def test_default_schema_matches_the_documented_features():
    f = DEFAULT_SCHEMA.features
    assert f["observation.images.ultrasound"].to_info() == {
        "dtype": "image", "shape": [256, 256, 1], "names": ["height", "width", "channels"]}
    assert f["observation.state"].dtype == "float32" and f["observation.state"].names == STATE_NAMES
    assert len(STATE_NAMES) == 13
    assert f["action"].dtype == "int64" and f["action"].shape == (1,)
    for k in ("label.stage", "label.gate", "label.stop"):
        assert f[k].dtype == "int64" and f[k].shape == (1,)
    assert f["label.distances"].shape == (6,) and f["label.view_scores"].shape == (2,)
    info = DEFAULT_SCHEMA.to_info_features()
    assert list(info)[-5:] == ["timestamp", "frame_index", "episode_index", "index", "task_index"]
    assert info["timestamp"] == {"dtype": "float32", "shape": [1], "names": None}


def test_info_round_trip_keeps_everything_including_value_ranges():
    block = json.loads(json.dumps(DEFAULT_SCHEMA.to_info_features()))
    back = DatasetSchema.from_info_features(block)
    assert back == DEFAULT_SCHEMA
    assert back.differences(DEFAULT_SCHEMA) == []
    assert back.features["label.stage"].value_range == (1.0, 2.0)


def test_schema_is_extensible_with_more_images_and_keeps_order():
    s = DEFAULT_SCHEMA.extended({"observation.images.ultrasound_small": Feature("image", (64, 64, 1))})
    assert s.image_keys == ("observation.images.ultrasound", "observation.images.ultrasound_small")
    assert list(s.features)[:-1] == list(DEFAULT_SCHEMA.features)
    smaller = s.without("label.view_scores")
    assert "label.view_scores" not in smaller.features
    assert any("label.view_scores" in d for d in smaller.differences(s))
    with pytest.raises(SchemaError, match="unknown"):
        s.without("nope")


@pytest.mark.parametrize("bad, message", [
    (lambda: Feature("video", (8, 8, 3)), "lossy"),
    (lambda: Feature("image", (8, 8, 2)), "1 or 3"),
    (lambda: Feature("float32", (2, 3)), "1-D"),
    (lambda: Feature("float16", (1,)), "not supported"),
    (lambda: Feature("float32", (3,), ("a", "b")), "names"),
    (lambda: DatasetSchema({"a/b": Feature("int64", (1,))}), "'/'"),
    (lambda: DatasetSchema({"index": Feature("int64", (1,))}), "added by the writer"),
    (lambda: DatasetSchema({}), "at least one"),
])
def test_invalid_schemas_are_rejected_with_a_reason(bad, message):
    with pytest.raises(SchemaError, match=message):
        bad()


def test_valid_frame_is_normalised_to_schema_dtypes_and_shapes():
    fr = good_frame()
    fr["observation.images.ultrasound"] = np.zeros((256, 256), np.uint8)  # 2-D gray accepted
    fr["observation.state"] = [0.0] * 13  # lists accepted
    out = DEFAULT_SCHEMA.validate_frame(fr)
    assert out["observation.images.ultrasound"].shape == (256, 256, 1)
    assert out["observation.state"].dtype == np.float32
    assert out["action"].dtype == np.int64 and out["action"].shape == (1,)
    assert DEFAULT_SCHEMA.validate_frame({**good_frame(), "action": NO_ACTION})["action"][0] == -1


@pytest.mark.parametrize("change, message", [
    ({"action": 12}, "outside the allowed range"),
    ({"label.stage": 3}, "outside the allowed range"),
    ({"action": 1.5}, "expected integers"),
    ({"observation.state": np.zeros(12, np.float32)}, "shape"),
    ({"observation.state": np.full(13, np.inf, np.float32)}, "infinite"),
    ({"observation.images.ultrasound": np.zeros((256, 256, 1), np.float32)}, "uint8"),
    ({"observation.images.ultrasound": np.zeros((128, 256, 1), np.uint8)}, "does not match"),
    ({"extra": 1}, "unknown keys"),
])
def test_bad_frames_are_rejected_naming_the_problem(change, message):
    with pytest.raises(SchemaError, match=message):
        DEFAULT_SCHEMA.validate_frame({**good_frame(), **change})


def test_missing_features_are_all_listed():
    fr = good_frame()
    del fr["action"], fr["label.gate"]
    with pytest.raises(SchemaError) as e:
        DEFAULT_SCHEMA.validate_frame(fr)
    assert "'action'" in str(e.value) and "'label.gate'" in str(e.value)


def test_arrow_schema_has_hugging_face_image_and_list_features():
    s = ultrasound_schema(32, 48).arrow_schema()
    hf = json.loads(s.metadata[b"huggingface"])["info"]["features"]
    assert hf["observation.images.ultrasound"] == {"_type": "Image"}
    assert hf["observation.state"] == {"feature": {"dtype": "float32", "_type": "Value"}, "length": 13, "_type": "List"}
    assert hf["action"] == {"dtype": "int64", "_type": "Value"}
    assert s.field("observation.images.ultrasound").type.num_fields == 2
    assert s.names[-5:] == list(STANDARD_FEATURES)
