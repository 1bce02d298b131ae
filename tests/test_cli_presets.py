"""The command line's world-preset choices are written out (so `radocc --help` does not import the
generator); they must name exactly the presets `radocc.data.synth.PRESETS` defines."""
from radocc.cli import build_parser
from radocc.data.synth import PRESETS


def _choices(command: str, flag: str) -> set[str]:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")  # the subcommands
    action = next(a for a in sub.choices[command]._actions if flag in a.option_strings)
    return set(action.choices)


def test_synth_offers_every_world_preset_and_study_the_study_worlds():
    assert _choices("synth", "--preset") == set(PRESETS)
    assert _choices("study", "--world-preset") == {k for k in PRESETS if k.startswith("study")}
