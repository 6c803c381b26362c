"""The recipe tests train on the train tests' toy shard set."""

from tests.services.train.conftest import toy_shards  # noqa: F401 (fixture)
