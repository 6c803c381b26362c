"""The steps that start from the shipped model (not part of ``all``): ``extend`` and ``reexport``.

``extend`` trains the shipped model further from its weights.pt and ships the outcome in its place when it
does better on the held-out photos; ``reexport`` exports the shipped weights again as the config now serves
them (``flip_test``, ``test_zoom``, ``quantize``). Either keeps of the old card what still holds of the
new graph (``keep_from_old_card``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from shared.modelcard import CARD_NAME, WEIGHTS_NAME
from shared.shards import write_json_atomic
from services.train.checkpoint import CHECKPOINT_NAME, checkpoint_parts, load_checkpoint
from services.train.lifted_graph import HELDOUT_3D_KEY

from recipes.default.context import Recipe, repo_commit
from recipes.default.stages import (average, eval_real, export, fit_run, lift_photos, real_errors, serve_int8,
                                    set_reproduce, shipped_lifting, synth)

#: The card's ``reproduce`` line of each ``extend`` step starts with this.
EXTEND_COMMAND = "python -m recipes.default.recipe extend"
REEXPORT_COMMAND = "python -m recipes.default.recipe reexport"
#: The checkpoint of an ``extend`` run averaged with its start (config ``extend.average_with_start``).
AVERAGED_NAME = "averaged.pt"
#: How far ``extend --reseed N`` moves the step's seeds, per unit of N.
RESEED_STRIDE = 1000


def shipped_card(recipe: Recipe) -> dict:
    return json.loads((recipe.model_dir / CARD_NAME).read_text())


def held_out_key(recipe: Recipe, card: dict) -> str:
    """The key of the shipped model's held-out results in its card's metrics."""
    return f"lsp:{recipe.held_out_lsp.name}/onnx:{card['id']}"


def extend_base(root: Path, version: str, reseed: int = 0) -> Path:
    """The folder of an ``extend`` step from model ``version``: ROOT/extend-VERSION, -reseedN for N > 0."""
    return root / (f"extend-{version}" + (f"-reseed{reseed}" if reseed else ""))


def extend_data(base: Path) -> list[Path]:
    """The shard folders an ``extend`` step in BASE trains on: the lifted pool photos, its synthetic set."""
    return [base / "lifted", base / "shards"]


@dataclass(frozen=True)
class ExtendPlan:
    """What one ``extend`` step does: where (``base``), the synthesis overrides, the lift's side fixing,
    the run's Settings fields, the gain it must beat (px) and whether its outcome is averaged with its start."""

    base: Path
    synthesis: dict
    fix_sides_px: float | None
    options: dict
    min_gain_px: float
    average_with_start: bool


def plan_extend(recipe: Recipe, card: dict, reseed: int = 0) -> ExtendPlan:
    """The plan of an ``extend`` step from the model of ``card`` (config ``extend``).

    Its seeds follow from the count of ``extend`` steps before it in the card's ``reproduce`` (new images
    and new augmentation draws each time: the lifted photos keep their ids, so one seed would replay the
    same augmented copies), plus ``reseed`` x RESEED_STRIDE. A step that grows the network (config
    ``context_blocks``, ``backbone_blocks``, ``global_context``, ``refine_blocks`` larger than the start has
    them) is not averaged: its start lacks the new parts.
    """
    more = dict(recipe.cfg["extend"])
    earlier = sum(c.startswith(EXTEND_COMMAND) for c in card["training"]["reproduce"])
    offset = earlier + reseed * RESEED_STRIDE
    images = more.pop("synthesis")
    fix_sides_px, min_gain = more.pop("fix_sides_px", None), more.pop("min_gain_px", 0.0)
    average_with_start = more.pop("average_with_start", False)
    base, weights = extend_base(recipe.root, card["version"], reseed), recipe.model_dir / WEIGHTS_NAME
    tune = {k: v for k, v in recipe.cfg["finetune"].items() if k != "synthetic_shards"}
    options = {**recipe.cfg["fit"], **tune, **more, "seed": more["seed"] + offset, "init_from": weights,
               "shards": extend_data(base)}
    grown = grown_parts(weights, options)
    if average_with_start and grown:
        print(f"extend: the run grows {grown} onto its start; its outcome is the run alone, not averaged")
        average_with_start = False
    return ExtendPlan(base, {**images, "seed": images["seed"] + offset}, fix_sides_px, options, min_gain,
                      average_with_start)


def grown_parts(start: Path, options: dict) -> list[str]:
    """The growable parts (``services.train.models.GROWABLE``) that a run of ``options`` from the checkpoint
    ``start`` makes larger than the start has them."""
    return [part for part, have in checkpoint_parts(load_checkpoint(start)).items() if options.get(part, 0) > have]


def extend_step(recipe: Recipe, reseed: int = 0) -> dict:
    """The shipped model trained further, shipped in its place when it does better on the held-out photos.

    In ROOT/extend-VERSION (VERSION: the starting model's): a small synthetic set of its own (config
    ``extend.synthesis``), the pool photos lifted with the model's own classes (with ``fix_sides_px``, the
    legs' or arms' sides of the annotations that the model finds swapped by over that many px swapped
    back), and a run of ``finetune``'s settings with the other ``extend`` fields over them, from
    models/default/weights.pt (``plan_extend``). With ``average_with_start`` the outcome is the mean of the
    run's weights and the start's (the run alone is measured too, in eval-run.json). The outcome replaces
    models/default when its 13-joint top-1 error is below the shipped card's by more than ``min_gain_px``;
    its card's ``reproduce`` is the old one plus this step, at the commit it ran. Resumable like the steps
    it is made of. Returns {"from", "to"} (px) and "shipped", and with averaging "run_alone" (px).
    """
    card, commit = shipped_card(recipe), repo_commit()
    weights, key = recipe.model_dir / WEIGHTS_NAME, held_out_key(recipe, card)
    plan = plan_extend(recipe, card, reseed)
    synth(recipe, plan.base / "shards", plan.synthesis)
    lift_photos(recipe, weights, plan.base / "lifted", fix_sides_px=plan.fix_sides_px)
    fit_run(plan.base / "finetune", plan.options)
    outcome = measure_outcome(recipe, plan, card["id"])
    before, after = card["metrics"][key]["pose_2d_px"]["top1"]["all"], real_errors(plan.base / "eval.json", key)["top1"]
    shipped = after < before - plan.min_gain_px
    if shipped:
        ship(recipe, outcome, plan.base / "eval.json", card,
             EXTEND_COMMAND + (f" --reseed {reseed}" if reseed else ""), commit)
    alone = {"run_alone": real_errors(plan.base / "eval-run.json")["top1"]} if plan.average_with_start else {}
    print(f"extend: held-out top-1 {before:.2f} -> {after:.2f} px"
          + (f" (averaged with the start; the run alone: {alone['run_alone']:.2f} px); " if alone else "; ")
          + (f"shipped to {recipe.model_dir}" if shipped
             else f"not shipped (not better by over {plan.min_gain_px} px)"))
    return {"from": before, "to": after, "shipped": shipped, **alone}


def measure_outcome(recipe: Recipe, plan: ExtendPlan, model_id: str) -> Path:
    """The step's outcome (the run, or its average with the start), exported with its weights to BASE/model
    and measured on the held-out photos with the mean pose beside it (BASE/eval.json), unless that is done
    already; returns the outcome's checkpoint."""
    base, start = plan.base, recipe.model_dir / WEIGHTS_NAME
    outcome = base / AVERAGED_NAME if plan.average_with_start else base / "finetune"
    if evaluates_last_checkpoint(base, plan.average_with_start):
        return outcome
    if plan.average_with_start:  # the run alone is measured too: what the average adds to it
        average([base / "finetune", start], outcome)
        export(recipe, base / "finetune", base / "model-run", model_id)
        eval_real(recipe, base / "model-run", base / "eval-run.json")
    export(recipe, outcome, base / "model", model_id, weights=True)
    eval_real(recipe, base / "model", base / "eval.json", baseline=True)  # the mean pose: from weights.pt
    return outcome


def evaluates_last_checkpoint(base: Path, averaged: bool = False) -> bool:
    """Whether BASE/eval.json is the evaluation of the step's outcome as it stands: written after the
    checkpoint of the run in BASE/finetune (a run trained again, or anew, since makes it stale), of a model
    (BASE/model) that is averaged with the step's start when ``averaged`` says so and only then."""
    evaluation, checkpoint, card = base / "eval.json", base / "finetune" / CHECKPOINT_NAME, base / "model" / CARD_NAME
    if not (evaluation.exists() and card.exists()):
        return False
    if ("averaged_with" in json.loads(card.read_text())["training"]) != averaged:
        return False
    return not checkpoint.exists() or evaluation.stat().st_mtime_ns > checkpoint.stat().st_mtime_ns


def ship(recipe: Recipe, checkpoint: Path, evaluation: Path, card: dict, command: str, commit: str) -> None:
    """Export ``checkpoint`` to the model folder with its weights and the metrics of ``evaluation``, served
    int8 with config ``quantize`` (``serve_int8``), its card's ``reproduce`` the shipped ``card``'s plus
    ``command`` (the step that made it, at ``commit``)."""
    export(recipe, checkpoint, recipe.model_dir, card["id"], evaluation, weights=True,
           lifting=shipped_lifting(recipe.model_dir))
    serve_int8(recipe, recipe.model_dir)
    keep_from_old_card(recipe.model_dir, card)
    set_reproduce(recipe.model_dir, [*card["training"]["reproduce"],
                                     f"{command}  # from version {card['version']}, at commit {commit}"])


def keep_from_old_card(model_dir: Path, old_card: dict) -> list[str]:
    """What the old card says of the shipped model that still holds, kept in the new card of ``model_dir``:
    how its lifting network was made (training ``lifting``) when the lifter is the same (lifting
    ``weights_sha256``), and its held-out-subject 3D figures (metrics ``HELDOUT_3D_KEY``) when the graph is
    the same byte for byte (``onnx_sha256``). Figures of another graph are left out, and the step says so.
    Returns the entries kept ("training.lifting", "metrics.<key>")."""
    card_path = model_dir / CARD_NAME
    new, kept = json.loads(card_path.read_text()), []
    made = old_card.get("training", {}).get("lifting")
    lifter = (new.get("lifting") or {}).get("weights_sha256")
    if made is not None and lifter is not None and lifter == (old_card.get("lifting") or {}).get("weights_sha256"):
        new["training"]["lifting"] = made
        kept.append("training.lifting")
    figures = old_card.get("metrics", {}).get(HELDOUT_3D_KEY)
    if figures is not None and new["onnx_sha256"] == old_card["onnx_sha256"]:
        new["metrics"][HELDOUT_3D_KEY] = figures
        kept.append(f"metrics.{HELDOUT_3D_KEY}")
    elif figures is not None:
        print(f"the card's {HELDOUT_3D_KEY} figures are not carried over to the new graph: measure it with "
              "`python -m recipes.default.recipe heldout3d`", flush=True)
    write_json_atomic(card_path, new)
    return kept


def reexport_step(recipe: Recipe) -> dict:
    """The shipped weights exported again under the config's serving options, in place of the old graph.

    What a graph adds to its weights at serving time (config ``flip_test``, ``test_zoom``, ``quantize``) may
    change while the weights stay: this exports models/default/weights.pt as the config now says into
    ROOT/reexport-VERSION/model (VERSION: the old graph's), measures it on the held-out photos with the mean
    pose beside it, and ships it with those metrics whatever the figure (the previous graph stays in the
    repository's history), so that the next ``extend`` compares its outcome with the weights as the config
    serves them. Returns {"from", "to"} (px, the 13-joint top-1 error of the old card and of the new graph).
    """
    card, commit = shipped_card(recipe), repo_commit()
    weights, key = recipe.model_dir / WEIGHTS_NAME, held_out_key(recipe, card)
    base = recipe.root / f"reexport-{card['version']}"
    export(recipe, weights, base / "model", card["id"], weights=True, lifting=shipped_lifting(recipe.model_dir))
    eval_real(recipe, base / "model", base / "eval.json", baseline=True)  # the mean pose: from its weights.pt
    ship(recipe, weights, base / "eval.json", card, REEXPORT_COMMAND, commit)
    before, after = card["metrics"][key]["pose_2d_px"]["top1"]["all"], real_errors(base / "eval.json", key)["top1"]
    print(f"reexport: held-out top-1 {before:.2f} -> {after:.2f} px; shipped to {recipe.model_dir}")
    return {"from": before, "to": after}
