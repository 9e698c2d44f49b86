"""The README's reference tables stay true to the code they describe."""

import os
import re

import config
from conftest import ROOT
import training.settings



def readme():
    with open(os.path.join(ROOT, "README.md"), encoding="utf-8") as stream:
        return stream.read()


def test_the_games_table_is_what_config_prints():
    assert config.markdown_table() in readme()


def test_every_train_flag_is_in_the_flags_table_with_its_default():
    text = readme()
    table = text[text.index("## train.py flags"):text.index("## model.py")]
    rows = {re.match(r"\| `([^`]+)`", line).group(1): line for line in table.splitlines() if line.startswith("| `")}
    flags_in_table = {flag.strip() for names in rows for flag in names.split(",")}
    parser = training.settings.build_parser()
    for action in parser._actions[1:]:  # after --help
        long_flag = action.option_strings[-1] if action.option_strings else action.dest.upper()
        assert long_flag in flags_in_table, long_flag
    settings = training.settings.Settings(game="cartpole_swingup")
    for names, line in rows.items():
        flag = names.split(",")[-1].strip()
        if flag.startswith("--"):
            default = getattr(settings, flag[2:])
            cell = line.split("|")[2].strip().strip("`")
            if isinstance(default, (int, float)) and not isinstance(default, bool):
                assert float(cell) == default, flag


def test_every_recipe_is_in_the_readme_as_its_flags():
    text = readme()
    for game_name in config.TRAINING_RECIPES:
        assert "| `%s` | `%s` |" % (game_name, training.settings.recipe_flags(game_name)) in text
