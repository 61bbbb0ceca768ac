import numpy as np
import tensorflow as tf
from hypothesis import given, settings, strategies as st

from pnf_jax.data import example_wire


def _proto(features):
  feature = {}
  for key, (values, dtype) in features.items():
    if dtype == "float32":
      feature[key] = tf.train.Feature(float_list=tf.train.FloatList(value=values))
    elif dtype == "int64":
      feature[key] = tf.train.Feature(int64_list=tf.train.Int64List(value=values))
    else:
      feature[key] = tf.train.Feature(bytes_list=tf.train.BytesList(value=values))
  return tf.train.Example(features=tf.train.Features(feature=feature))


@settings(max_examples=60, deadline=None)
@given(ints=st.lists(st.integers(-2**63, 2**63 - 1), max_size=50),
       floats=st.lists(st.floats(allow_nan=False, width=32), max_size=50),
       strings=st.lists(st.binary(max_size=40), max_size=3))
def test_encoding_matches_protobuf(ints, floats, strings):
  features = {"a/int": (ints, "int64"), "b/float": (floats, "float32"), "c/str": (strings, "string")}
  ours = example_wire.encode_example(
      (k, example_wire.encode_feature(np.asarray(v, dtype={"int64": np.int64, "float32": np.float32}
                                                 .get(d, object)), d))
      for k, (v, d) in features.items())
  decoded = tf.train.Example.FromString(ours)
  assert decoded == _proto(features)


def test_large_arrays_use_the_fast_paths_exactly():
  small = np.arange(-1, 20000, dtype=np.int64)  # the lookup-table range and beyond
  wide = np.array([2**40, -5, 0, 127, 128, 2**62], np.int64)
  for values in (small, wide, np.zeros(30000, np.int64)):
    ours = example_wire.encode_example([("x", example_wire.encode_feature(values, "int64"))])
    got = tf.train.Example.FromString(ours).features.feature["x"].int64_list.value
    np.testing.assert_array_equal(np.array(got, np.int64), values)
