"""The recipe tests train on the train tests' toy shard set, and start from its trained toy run."""

from tests.services.train.conftest import toy_shards, trained_run  # noqa: F401 (fixtures)
