"""The RQ jobs on a real Redis, run by an in-process burst worker."""

import redis
from rq import Queue, SimpleWorker

from services.common.onnx_model import load_model_card
from services.train import jobs
from tests.support import REPO, burst


def test_fit_then_export_as_jobs_on_the_train_queue(redis_url, toy_shards, tmp_path):
    conn = redis.Redis.from_url(redis_url)
    queue = Queue(jobs.QUEUE, connection=conn)
    run = str(tmp_path / "run")
    fit = queue.enqueue("services.train.jobs.fit_job", shards=[str(toy_shards)], run_dir=run, num_classes=4,
                        batch_size=4, max_steps=2, num_workers=0, device="cpu", val_fraction=0.2, log_every=1,
                        job_timeout=600)
    export = queue.enqueue(jobs.export_job, checkpoint=run, out_dir=str(tmp_path / "model"), depends_on=fit)
    bad = queue.enqueue(jobs.fit_job, shards=[str(tmp_path / "absent")], run_dir=str(tmp_path / "r2"))
    burst(SimpleWorker([queue], connection=conn))

    assert fit.get_status(refresh=True) == "finished", fit.latest_result().exc_string
    assert fit.return_value()["step"] == 2
    assert export.get_status(refresh=True) == "finished", export.latest_result().exc_string
    assert export.return_value() == load_model_card(tmp_path / "model")
    assert bad.get_status(refresh=True) == "failed"
    assert "shard directory does not exist" in bad.latest_result().exc_string


def test_an_eval_job_takes_its_paths_as_strings(redis_url, toy_shards, tmp_path):
    conn = redis.Redis.from_url(redis_url)
    queue = Queue(jobs.QUEUE, connection=conn)
    sample = REPO / "data" / "sample" / "lspet-sample"
    job = queue.enqueue(jobs.eval_job, baseline=True, baseline_shards=[str(toy_shards)], lsp=str(sample),
                        out=str(tmp_path / "eval.json"))
    burst(SimpleWorker([queue], connection=conn))

    assert job.get_status(refresh=True) == "finished", job.latest_result().exc_string
    assert list(job.return_value()["results"]) == ["lsp:lspet-sample/mean-pose"]
    assert (tmp_path / "eval.json").exists()
