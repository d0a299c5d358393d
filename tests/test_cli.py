"""The one command-line convention: tyro flags on one config dataclass per command, defaults layered
(preset, then config file, then flags; for hecrl-eval the checkpoint), --help with every key, and
--print-config. Also: every command written in the README and docs/ parses."""

import json
import re
import shlex
from pathlib import Path

import pytest

from hecrl_agents.cli.eval import main as eval_main
from hecrl_agents.cli.eval import parse_eval
from hecrl_agents.cli.report import main as report_main
from hecrl_agents.cli.sweep import main as sweep_main
from hecrl_agents.cli.train import main as train_main
from hecrl_agents.cli.train import parse_train
from hecrl_agents.config import ConfigError, all_keys, build_config, to_dict
from hecrl_agents.train import Trainer
from hecrl_data.cli.collect import main as collect_main
from hecrl_data.collect import CollectConfig, collect
from hecrl_envs.cli.demo import main as demo_main

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def wide_help(monkeypatch):
    monkeypatch.setenv("COLUMNS", "120")  # one column of options in tyro's help, lines rarely wrapped


def run(main, argv, capsys) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of a command's main(argv)."""
    try:
        main(argv)
        code = 0
    except SystemExit as exit:
        code = exit.code or 0
    out = capsys.readouterr()
    return code, out.out, out.err


def option_line(help_text: str, flag: str) -> str:
    """The help of ``flag``: its line and the lines below it up to the next option."""
    lines = [line.strip("│ ") for line in help_text.splitlines()]
    starts = [i for i, line in enumerate(lines) if re.match(rf"\s*{re.escape(flag)}(\s|,|$)", line)]
    assert starts, f"{flag} is not in the help"
    block = [lines[starts[0]]]
    for line in lines[starts[0] + 1 :]:
        if not line or line.startswith(("-", "─", "╰", "╭")):
            break
        block.append(line)
    return " ".join(" ".join(block).split())


def test_train_help_lists_every_key_with_its_docstring_and_default(capsys):
    code, out, _ = run(train_main, ["--preset", "smoke/ec-sgiql", "--help"], capsys)
    assert code == 0
    for key in all_keys():
        option_line(out, "--" + key.replace("_", "-"))
    assert "Weight of the behaviour-cloning term of DDPG+BC. (default: 0.1)" in option_line(
        out, "--iql.alpha"
    )
    assert "(default: 300)" in option_line(out, "--steps")  # the preset's, not the class's 100000
    assert "(default: 4)" in option_line(out, "--sgiql.diffuser.layers")
    assert "(default: 100)" in option_line(out, "--eval.max-steps")
    assert "{gciql,hiql,ec-iql,ec-sgiql,ec-diffuser}" in option_line(out, "--agent")
    for flag in ("--config", "--print-config", "--eit.embed-dim", "--ecd.horizon"):
        option_line(out, flag)
    assert "smoke/ec-sgiql" in out and "hecrl-train encoder|encode|pipeline" in out


def test_defaults_then_preset_then_file_then_flags(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text('preset = "smoke/gciql"\nsteps = 7\n[iql]\nalpha = 0.25\n[eval]\nvideos = 0\n')
    config = parse_train(["--preset", "stack-cube-state/hiql", "--config", str(path), "--steps", "9"])
    assert config.preset == "stack-cube-state/hiql" and config.agent == "hiql"  # the flag's preset wins
    assert config.iql.alpha == 0.25  # the file over the preset's 0.2
    assert config.steps == 9  # the flag over the file
    assert config.eval.videos == 0 and config.eval.episodes == 200  # file, preset
    assert config.batch_size == 512 and config.iql.expectile == 0.9  # the defaults
    assert parse_train(["--config", str(path)]).agent == "gciql"  # the file's own preset
    flags = parse_train(["--preset", "smoke/ec-sgiql", "--eval.max_steps", "None", "--sgiql.no-use-filter"])
    assert flags.eval.max_steps is None and flags.sgiql.use_filter is False and flags.sgiql.num_samples == 32
    same = build_config(str(path), ["preset=stack-cube-state/hiql", "steps=9"])  # the library's layers
    assert to_dict(same) == to_dict(config)


def test_print_config_prints_what_config_reads_back(tmp_path, capsys):
    argv = ["--preset", "smoke/ec-sgiql", "--iql.alpha", "0.3", "--eval.max-steps", "7", "--dataset", "d"]
    code, out, _ = run(train_main, [*argv, "--print-config"], capsys)
    assert code == 0
    printed = json.loads(out)
    assert printed == to_dict(parse_train(argv)) and printed["iql"]["alpha"] == 0.3
    (tmp_path / "resolved.json").write_text(out)
    assert to_dict(parse_train(["--config", str(tmp_path / "resolved.json")])) == printed


def test_unknown_keys_values_and_presets_are_clear_errors(tmp_path, capsys):
    code, _, err = run(train_main, ["--iql.alpah", "0.2"], capsys)
    assert code == 2 and "Unrecognized options: --iql.alpah" in err and "--iql.alpha" in err
    code, _, err = run(train_main, ["--agent", "sac"], capsys)
    assert code == 2 and "sac" in err and "ec-sgiql" in err
    code, _, err = run(train_main, ["--preset", "smoke/ec-sgiq", "--dataset", "d"], capsys)
    assert code == 2 and "unknown preset 'smoke/ec-sgiq'; did you mean 'smoke/ec-sgiql'?" in err
    (tmp_path / "bad.toml").write_text("[iql]\nalpah = 0.2\n")
    with pytest.raises(ConfigError, match=r"unknown config key 'iql.alpah'; did you mean 'iql.alpha'\?"):
        parse_train(["--config", str(tmp_path / "bad.toml")])
    code, _, err = run(train_main, ["--steps", "300"], capsys)
    assert code == 2 and "no dataset: pass --dataset DIR" in err


def test_encoder_command(tmp_path, capsys):
    argv = ["encoder", "--preset", "smoke/vqvae", "--vqvae.channel-mult", "1", "2", "2", "--dataset", "d"]
    code, out, _ = run(train_main, [*argv, "--print-config"], capsys)
    printed = json.loads(out)
    assert code == 0 and printed["model"] == "vqvae" and printed["vqvae"]["channel_mult"] == [1, 2, 2]
    assert printed["vqvae"]["base_channels"] == 16 and printed["steps"] == 200  # the preset's
    (tmp_path / "enc.json").write_text(out)
    code, again, _ = run(
        train_main, ["encoder", "--config", str(tmp_path / "enc.json"), "--print-config"], capsys
    )
    assert code == 0 and json.loads(again) == printed
    code, _, err = run(train_main, ["encoder", "--model", "vqvae", "--dlp.num-particles", "3"], capsys)
    assert code == 2 and "--dlp.* keys are for another model than --model vqvae" in err
    code, out, _ = run(train_main, ["encoder", "--preset", "scene/dlp", "--help"], capsys)
    assert code == 0 and "(default: 24)" in option_line(out, "--dlp.num-particles")
    assert "--dlp.lr " not in out and "--dlp.warmup-epochs" not in out  # the trainer's own keys instead
    option_line(out, "--warmup-steps")
    code, out, _ = run(
        train_main, ["encode", "--encoder", "e.pt", "--batch-size", "8", "--print-config"], capsys
    )
    assert code == 0 and json.loads(out)["batch_size"] == 8
    code, _, err = run(train_main, ["encode", "--encoder", "e.pt"], capsys)
    assert code == 2 and "hecrl-train encode needs --dataset" in err
    code, out, _ = run(
        train_main, ["pipeline", "--encoder", "vqvae", "--agent", "gciql", "--print-config"], capsys
    )
    assert code == 0 and json.loads(out)["agent"] == "gciql"


def test_collect_and_demo_follow_the_convention(tmp_path, capsys):
    code, out, _ = run(
        collect_main, ["--env", "E", "--episodes", "3", "--out", "o", "--print-config"], capsys
    )
    assert code == 0 and json.loads(out)["episodes"] == 3 and json.loads(out)["workers"] == 1
    code, _, err = run(
        collect_main, ["--env", "HECRL/PPP-Cube-1-v0", "--episodes", "0", "--out", "o"], capsys
    )
    assert code == 2 and "--episodes must be >= 1, got 0" in err
    code, out, _ = run(demo_main, ["--steps", "5", "--print-config"], capsys)
    assert code == 0 and json.loads(out) == {
        "env_id": "HECRL/PPP-Cube-3-v0",
        "seed": 0,
        "steps": 5,
        "out": "runs/demo",
    }
    code, _, err = run(demo_main, ["--env-id", "HECRL/Nope-v0"], capsys)
    assert code == 2 and "env_id 'HECRL/Nope-v0' is not one of" in err


# ----- hecrl-eval: defaults from the checkpoint -----
@pytest.fixture(scope="module")
def sgiql_checkpoint(tmp_path_factory) -> str:
    root = tmp_path_factory.mktemp("cli")
    data = collect(CollectConfig(env="HECRL/PPP-Cube-1-v0", episodes=2, out=root / "data", episode_length=20))
    keys = {
        "agent": "ec-sgiql",
        "dataset": str(data.root),
        "out": str(root / "run"),
        "steps": 1,
        "batch_size": 16,
        "eval_every": 1,
        "iql.hidden_dim": 16,
        "iql.num_layers": 1,
        "eit.embed_dim": 16,
        "eit.heads": 2,
        "eit.hidden_dim": 16,
        "sgiql.diffuser.layers": 1,
        "sgiql.diffuser.embed_dim": 16,
        "sgiql.diffuser.heads": 2,
        "sgiql.diffuser.hidden_dim": 16,
        "sgiql.num_samples": 4,
        "sgiql.subgoal_interval": 2,
        "eval.episodes": 1,
        "eval.max_steps": 6,
        "eval.seed": 5,
        "eval.videos": 0,
    }
    Trainer(build_config(base=keys)).run()
    return str(root / "run" / "checkpoints" / "latest.pt")


def test_eval_defaults_come_from_the_checkpoint_and_only_given_flags_change_them(sgiql_checkpoint, capsys):
    argv = ["--checkpoint", sgiql_checkpoint, "--eval.episodes", "2", "--sgiql.num-samples", "8"]
    command, agent, _, _ = parse_eval([*argv, "--variant", "ec-iql"])
    assert (command.eval.episodes, command.eval.max_steps, command.eval.seed) == (2, 6, 5)  # flag, checkpoint
    assert command.sgiql.num_samples == 8 and command.sgiql.subgoal_interval == 2  # flag, checkpoint (not 25)
    assert command.sgiql.disable_subgoals is True  # the variant
    command, *_ = parse_eval(["--checkpoint", sgiql_checkpoint, "--variant", "random-sample"])
    assert command.sgiql.num_samples == 1  # the variant's
    command, *_ = parse_eval(
        ["--checkpoint", sgiql_checkpoint, "--variant", "random-sample", "--sgiql.num-samples", "3"]
    )
    assert command.sgiql.num_samples == 3  # a flag wins over the variant
    code, out, _ = run(eval_main, ["--checkpoint", sgiql_checkpoint, "--help"], capsys)
    assert code == 0 and "(default: 6)" in option_line(out, "--eval.max-steps")
    assert "(default: 2)" in option_line(out, "--sgiql.subgoal-interval")
    assert "--sgiql.diffuser" not in out and "--sgiql.generator" not in out  # training keys are not offered
    code, out, _ = run(eval_main, [*argv, "--print-config"], capsys)
    printed = json.loads(out)
    assert code == 0 and printed["eval"]["max_steps"] == 6 and printed["sgiql"]["num_samples"] == 8
    code, out, _ = run(eval_main, [*argv, "--out", str(Path(sgiql_checkpoint).parent / "e")], capsys)
    report = json.loads(out.rsplit("\nwrote ", 1)[0])
    assert code == 0 and report["metrics"]["episodes"] == 2 and report["metrics"]["steps"] == 6
    assert report["sgiql"]["num_samples"] == 8 and report["sgiql"]["subgoal_interval"] == 2
    assert agent.sgiql.disable_subgoals is True
    code, _, err = run(eval_main, ["--eval.episodes", "2"], capsys)
    assert code == 2 and "--checkpoint" in err


def test_rerunning_the_same_train_command_resumes(sgiql_checkpoint, capsys):
    root = Path(sgiql_checkpoint).parents[2]
    argv = [
        "--agent",
        "gciql",
        "--dataset",
        str(root / "data"),
        "--out",
        str(root / "again"),
        "--batch-size",
        "16",
    ]
    argv += [
        "--iql.hidden-dim",
        "16",
        "--iql.num-layers",
        "1",
        "--eval.episodes",
        "1",
        "--eval.max-steps",
        "3",
    ]
    assert run(train_main, [*argv, "--steps", "2"], capsys)[0] == 0
    code, out, err = run(train_main, [*argv, "--steps", "4"], capsys)
    assert code == 0 and "gciql (resumed)" in err and '"step": 4' in out
    code, _, err = run(train_main, [*argv, "--steps", "4", "--iql.alpha", "0.5"], capsys)
    assert code == 2 and "different settings (saved -> now: iql.alpha: " in err
    assert "-> 0.5); use a new --out" in err


# ----- the commands the README and docs/ show -----
def documented_commands() -> list[tuple[str, list[str]]]:
    """(file, argv) of every `uv run hecrl-...` in a code block of README.md and docs/*.md."""
    found = []
    for path in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        if path.name.startswith("benchmarks"):
            continue  # recorded runs, not instructions
        blocks = re.findall(r"```bash\n(.*?)```", path.read_text(), flags=re.S)
        for line in "\n".join(blocks).splitlines():
            for part in line.split("&&"):
                words = shlex.split(part, comments=True)
                if words[:2] == ["uv", "run"] and words[2].startswith("hecrl-"):
                    found.append((path.name, words[2:]))
    return found


def test_documented_commands_parse(sgiql_checkpoint, capsys):
    from hecrl_data.cli.data import main as data_main

    mains = {"hecrl-train": train_main, "hecrl-eval": eval_main, "hecrl-collect": collect_main}
    mains["hecrl-envs-demo"] = demo_main
    mains["hecrl-sweep"], mains["hecrl-report"] = sweep_main, report_main
    commands = documented_commands()
    assert {argv[0] for _, argv in commands} >= {"hecrl-train", "hecrl-eval", "hecrl-collect", "hecrl-data"}
    for where, argv in commands:
        name, args = argv[0], argv[1:]
        if name == "hecrl-data":
            code, _, err = run(data_main, [args[0], "--help"], capsys)  # its subcommands, positionals
            assert code == 0, f"{where}: {shlex.join(argv)}: {err}"
            continue
        for flag in ("--checkpoint", "--subgoal-checkpoint"):
            if flag in args:  # a real checkpoint, so the defaults can be read
                args[args.index(flag) + 1] = sgiql_checkpoint
        code, out, err = run(mains[name], [*args, "--print-config"], capsys)
        assert code == 0 and out.lstrip().startswith("{"), f"{where}: {shlex.join(argv)}:\n{err}"


def test_ci_runs_the_readme_test_command():
    block = re.search(r"```bash\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S).group(1)
    opening = [line.split("#")[0].strip() for line in block.splitlines()]
    assert len(opening) == 2 and opening[0].startswith(
        "pip install uv && uv run hecrl-sweep experiments/quickstart.toml"
    )
    assert opening[1] == "pip install uv && uv run pytest"
    assert opening[1] in (ROOT / ".ci" / "run").read_text().splitlines()
