"""services.train.card: the card names no folder of the machine it was made on."""

from services.train import card


def test_portable_writes_the_named_folders_by_their_names_and_leaves_the_rest():
    names = {"/data/run": "$RECIPE_ROOT", "/repo": ""}
    command = "python -m services.train fit --run-dir /repo/var/x --shards /data/run/l /data/run/s"
    got = card.portable({"command": command,
                         "paths": ["/repo", "/repo2/x", "/other/repo/y", "lsp:/repo/data/lspet", "'/data/run'"],
                         "steps": 3, "none": None}, names)
    assert got == {"command": "python -m services.train fit --run-dir var/x --shards $RECIPE_ROOT/l $RECIPE_ROOT/s",
                   "paths": [".", "/repo2/x", "/other/repo/y", "lsp:data/lspet", "'$RECIPE_ROOT'"],
                   "steps": 3, "none": None}


def test_the_recipe_root_is_named_before_the_repository_that_may_hold_it(monkeypatch):
    monkeypatch.setenv(card.ROOT_VARIABLE, str(card.REPO / "var" / "elsewhere"))
    names = card.path_names()
    assert list(names.values()) == ["$RECIPE_ROOT", ""]
    assert card.portable(f"{card.REPO}/var/elsewhere/train", names) == "$RECIPE_ROOT/train"
    assert card.portable(f"{card.REPO}/models/default/weights.pt", names) == "models/default/weights.pt"
    monkeypatch.delenv(card.ROOT_VARIABLE)
    assert card.path_names() == {str(card.REPO): ""}
