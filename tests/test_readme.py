"""The README's reference tables stay true to the code they describe, and the guide, docs/results.md and
bench/README.md keep what moved between them findable."""

import os
import re

import config
from conftest import ROOT
import training.settings

DOCS = ("README.md", "docs/results.md", "bench/README.md", "log/README.md")


def read(name):
    with open(os.path.join(ROOT, name), encoding="utf-8") as stream:
        return stream.read()


def readme():
    return read("README.md")


def section(text, heading):
    """The text under `heading` (a whole heading line) up to the next heading of the same or a higher level."""
    level = heading.split(" ")[0]
    start = text.index("\n" + heading + "\n") + 1
    following = re.compile(r"^#{1,%d} " % len(level), re.MULTILINE)
    found = following.search(text, start + len(heading))
    return text[start:found.start() if found else len(text)]


def table_under(text, header):
    """The rows of the markdown table whose header line is `header`, up to the table's end."""
    lines = text[text.index(header + "\n"):].splitlines()
    rows = []
    for line in lines[2:]:  # after the header and its |---| line
        if not line.startswith("|"):
            break
        rows.append(line)
    return rows


def test_the_games_table_is_what_config_prints():
    assert config.markdown_table() in section(readme(), "## Games")


def test_every_train_flag_is_in_the_flags_table_with_its_default():
    table = table_under(section(readme(), "## train.py flags"), "| flag | default | meaning |")
    rows = {re.match(r"\| `([^`]+)`", line).group(1): line for line in table}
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
    text = section(readme(), "## train.py flags")
    for game_name in config.TRAINING_RECIPES:
        assert "| `%s` | %s |" % (game_name, training.settings.recipe_flags(game_name)) in text


def test_the_readme_keeps_the_guide_s_sections_in_order():
    headings = re.findall(r"^## (.+)$", readme(), re.MULTILINE)
    wanted = ["Quick start", "How it works", "train.py flags", "Games", "model.py", "Running on a cluster",
              "Log files and resuming", "Watching a run live", "Progress plots", "Layout"]
    found = [next(index for index, heading in enumerate(headings) if heading.startswith(name)) for name in wanted]
    assert found == sorted(found), headings


def test_the_layout_names_every_module_and_folder():
    layout = section(readme(), "## Layout")
    named = set(re.findall(r"^    (\S+)", layout, re.MULTILINE))
    for directory in ("", "training", "mpi"):
        for entry in os.listdir(os.path.join(ROOT, directory)):
            if entry.endswith(".py") and entry != "__init__.py":
                path = os.path.join(directory, entry) if directory else entry
                assert path in named, path
    for folder in ("custom_envs/", "bench/", "cluster/", "zoo/", "docs/", "tests/"):
        assert folder in named, folder


def test_bench_readme_gives_every_script_its_command():
    scripts = read("bench/README.md")
    for entry in sorted(os.listdir(os.path.join(ROOT, "bench"))):
        if entry.endswith(".py") and entry != "__init__.py":
            assert "| `%s` |" % entry in scripts, entry
            if entry != "cpu_free_env.py":  # registers envs; its command is a train.py run on them
                assert "`python bench/%s" % entry in scripts, entry


def test_results_keep_the_checkpoints_first():
    headings = re.findall(r"^## (.+)$", read("docs/results.md"), re.MULTILINE)
    assert headings[0] == "Checkpoints (v3: data only)", headings


def slug(heading):
    """GitHub's anchor for a heading: lower case, punctuation but `-` and `_` dropped, spaces to `-`."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_every_relative_link_in_the_docs_reaches_a_file_and_heading():
    for name in DOCS:
        text = read(name)
        assert "../shared/" not in text, name
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+://", target):
                continue
            path, _, anchor = target.partition("#")
            resolved = os.path.normpath(os.path.join(ROOT, os.path.dirname(name), path)) if path else \
                os.path.join(ROOT, name)
            assert os.path.exists(resolved), (name, target)
            if anchor:
                with open(resolved, encoding="utf-8") as stream:
                    anchors = {slug(heading) for heading in re.findall(r"^#+ (.+)$", stream.read(), re.MULTILINE)}
                assert anchor in anchors, (name, target)
