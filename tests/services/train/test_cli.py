import json
import subprocess
import sys

from services.train.__main__ import main
from tests.support import REPO

FAST = ["--arch", "compact", "--num-classes", "4", "--batch-size", "8", "--num-workers", "0", "--device", "cpu",
        "--val-fraction", "0.2", "--log-every", "1", "--warmup-steps", "1"]


def test_fit_resume_export_eval_from_the_command_line(toy_shards, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["fit", "--shards", str(toy_shards), "--run-dir", str(run), "--max-steps", "2", *FAST]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["step"] == 2

    # Resume keeps the run's settings; only --max-steps changes.
    assert main(["fit", "--run-dir", str(run), "--resume", "--max-steps", "3"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (result["start_step"], result["step"]) == (2, 3)

    assert main(["export", "--checkpoint", str(run), "--out", str(tmp_path / "model")]) == 0
    card = json.loads(capsys.readouterr().out)
    assert card["num_classes"] == 4 and card["top_k"] == 4
    saved = json.loads((tmp_path / "model" / "model.json").read_text())
    assert saved["training"]["command"].startswith("python -m services.train fit --shards")
    assert saved["training"]["resume_commands"] == [f"python -m services.train fit --run-dir {run} --resume "
                                                    "--max-steps 3"]
    assert saved["training"]["steps"] == 3

    out = tmp_path / "eval.json"
    assert main(["eval", "--model", str(tmp_path / "model"), "--baseline", "--checkpoint", str(run),
                 "--shards", str(toy_shards), "--val-fraction", "0.2", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "PA-MPJPE" in printed and "mean-pose" in printed
    assert len(json.loads(out.read_text())["results"]) == 3

    # The eval results can go into a card.
    assert main(["export", "--checkpoint", str(run), "--out", str(tmp_path / "m2"), "--metrics", str(out),
                 "--model-id", "toy"]) == 0
    card2 = json.loads((tmp_path / "m2" / "model.json").read_text())
    assert card2["id"] == "toy" and len(card2["metrics"]) == 3


def test_bad_input_ends_with_a_clear_message_and_status_2(tmp_path):
    (tmp_path / "empty").mkdir()
    proc = subprocess.run([sys.executable, "-m", "services.train", "fit", "--shards", str(tmp_path / "empty"),
                           "--run-dir", str(tmp_path / "run")], cwd=REPO, capture_output=True, text=True)
    assert proc.returncode == 2
    assert "holds no *.tar shard" in proc.stderr and "Traceback" not in proc.stderr


def test_an_invalid_setting_is_refused_before_any_work(toy_shards, tmp_path, capsys):
    assert main(["fit", "--shards", str(toy_shards), "--run-dir", str(tmp_path), "--batch-size", "0"]) == 2
    assert "batch_size" in capsys.readouterr().err
    assert not (tmp_path / "checkpoint.pt").exists()


def test_eval_takes_the_baseline_from_shards_it_does_not_evaluate_on(toy_shards, tmp_path, capsys):
    out = tmp_path / "eval.json"
    assert main(["eval", "--baseline", "--baseline-shards", str(toy_shards),
                 "--lsp", str(REPO / "data" / "sample" / "lspet-sample"), "--out", str(out)]) == 0
    assert "mean-pose" in capsys.readouterr().out
    assert list(json.loads(out.read_text())["results"]) == ["lsp:lspet-sample/mean-pose"]


def test_sigterm_to_the_process_group_checkpoints_the_step_and_the_run_resumes(toy_shards, tmp_path):
    import os
    import signal
    import time

    from services.train.__main__ import STOPPED_EXIT
    from services.train.checkpoint import load_checkpoint

    run = tmp_path / "run"
    fast = [a if a != "0" else "1" for a in FAST]  # one data worker: the group's signal reaches it too
    proc = subprocess.Popen([sys.executable, "-m", "services.train", "fit", "--shards", str(toy_shards),
                             "--run-dir", str(run), "--max-steps", "100000", "--checkpoint-every", "100000", *fast],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    log, deadline = run / "metrics.jsonl", time.monotonic() + 120
    while not (log.exists() and len(log.read_text().splitlines()) >= 3) and time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGTERM)  # as `kill -TERM -PGID` or a container stop sends it
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == STOPPED_EXIT == 143, err
    result = json.loads(out.strip().splitlines()[-1])
    assert result["stopped"] and 3 <= result["step"] < 100000
    assert load_checkpoint(run)["step"] == result["step"]  # the step it was on, not the last multiple of 100000
    assert f"stopped by SIGTERM at step {result['step']}" in err and "--resume" in err

    assert main(["fit", "--run-dir", str(run), "--resume", "--max-steps", str(result["step"] + 2)]) == 0
    assert load_checkpoint(run)["step"] == result["step"] + 2
