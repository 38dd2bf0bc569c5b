"""``streamcache-vggt export-hub``: the self-contained Hub folder from the command line, its card's licence agreeing
with ``--license``, and one-line errors (exit 2) that write nothing."""

from __future__ import annotations

import json

import pytest

from streamcache_vggt.cli.main import main
from streamcache_vggt.hub.export import check_hub_code, hub_code_files


def _card_metadata(card: str) -> list[str]:
    assert card.startswith("---\n")
    return card.split("---\n")[1].splitlines()


def test_export_hub_writes_a_folder_whose_card_and_licence_agree(tmp_path, capsys):
    out = tmp_path / "hub"
    assert main(["export-hub", "demo", str(out), "--license", "apache-2.0"]) == 0
    printed = capsys.readouterr().out
    assert f"wrote {out}:" in printed and "licence: apache-2.0" in printed
    names = {path.name for path in out.iterdir()}
    assert {"config.json", "preprocessor_config.json", "model.safetensors", "README.md"} <= names
    assert set(hub_code_files()) <= names and check_hub_code(out) == []
    assert json.loads((out / "config.json").read_text())["auto_map"]["AutoModel"].endswith("StreamVGGTModel")
    card = (out / "README.md").read_text()
    assert "license: apache-2.0" in _card_metadata(card)
    licence = card[card.index("## Licence"):]
    assert "released under `apache-2.0`" in licence and "non-commercial" not in licence


def test_without_a_licence_the_card_says_the_checkpoints_licence_applies(tmp_path):
    out = tmp_path / "hub"
    assert main(["export-hub", "demo", str(out), "--base-model", "lch01/StreamVGGT"]) == 0
    card = (out / "README.md").read_text()
    metadata = _card_metadata(card)
    assert "base_model: lch01/StreamVGGT" in metadata and not any(line.startswith("license:") for line in metadata)
    assert "keep the licence of the checkpoint they come from" in card[card.index("## Licence"):]


def test_a_licence_with_a_base_model_names_both(tmp_path):
    out = tmp_path / "hub"
    options = ["--license", "cc-by-nc-sa-4.0", "--base-model", "lch01/StreamVGGT"]
    assert main(["export-hub", "demo", str(out), *options]) == 0
    licence = (out / "README.md").read_text().split("## Licence")[1]
    assert "released under `cc-by-nc-sa-4.0`" in licence and "come from `lch01/StreamVGGT`" in licence


@pytest.mark.parametrize(
    "arguments,message",
    [
        (["--license", "Apache 2.0"], "--license 'Apache 2.0' is not a Hub licence identifier"),
        (["--license", "mit\nlicense: other"], "is not a Hub licence identifier"),
    ],
)
def test_a_bad_licence_is_a_one_line_error_and_writes_nothing(tmp_path, capsys, arguments, message):
    out = tmp_path / "hub"
    assert main(["export-hub", "demo", str(out), *arguments]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and error.startswith("streamcache-vggt export-hub: error: ") and message in error
    assert not out.exists()


def test_an_output_that_is_a_file_or_a_missing_model_is_a_one_line_error(tmp_path, capsys):
    existing = tmp_path / "file.txt"
    existing.write_text("x")
    assert main(["export-hub", "demo", str(existing)]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "is an existing file; expected a folder" in error
    assert main(["export-hub", str(tmp_path / "no_such_model"), str(tmp_path / "out")]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and error.startswith("streamcache-vggt export-hub: error: ")
    assert "Traceback" not in error and not (tmp_path / "out").exists()
