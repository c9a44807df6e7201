"""``rtctl sim`` says truthfully what happened (issue 13, items 1 and 5)."""

import json

import pytest

import plants
from rtctl.commands import sim as cli
from rtctl.sim import command as sim
from rtctl.cli import main
from rtctl.controller.gains import tuned_path


def run_json(capsys, *argv):
    """(exit status, the JSON, stderr without the cold start's progress lines)."""
    code = main(["sim", *argv, "--json"])
    captured = capsys.readouterr()
    return code, json.loads(captured.out), without_cold_start(captured.err)


def without_cold_start(err: str) -> str:
    """stderr less the lines a cold start (an empty kernel cache) adds before the run."""
    return "".join(line for line in err.splitlines(keepends=True)
                   if not line.startswith(("rtctl: first run", "rtctl: derived", "rtctl: compiled")))


def test_the_cart_leaving_the_rail_is_not_converged(capsys):
    """The LQR peer from 0.23 rad with encoders takes the cart to 0.60 m: past the +-0.5 m rail."""
    code, summary, err = run_json(capsys, "cartpole", "--gains", "tuned-lqr", "--ic", "theta=0.23", "--digital")
    assert summary["state_limits"] == {"x": 0.5}
    assert summary["left_state_limits"] is True and summary["left_state_limits_at_s"] < 1.0
    assert summary["peak_abs_state"]["x"] > 0.5
    assert summary["converged"] is False and summary["time_to_converge_s"] is None
    assert code == 1
    err = without_cold_start(err)
    assert err.count("\n") == 1 and "x left its limit +-0.5 m" in err


def test_the_table_prints_the_state_limits(capsys):
    assert main(["sim", "cartpole", "--gains", "tuned-lqr", "--ic", "theta=0.23", "--digital"]) == 1
    out = capsys.readouterr().out
    assert "|x| <= 0.5 m" in out and "LEFT at t = " in out
    assert "converged    no" in out


def test_default_tolerances_separate_positions_and_velocities(capsys):
    """With encoders the velocities ripple by a few hundredths: 0.01 on every state called the
    tuned cart-pole settled at 9.9 s; positions 0.01 and velocities 0.05 give its 2.2 s."""
    code, summary, _ = run_json(capsys, "cartpole", "--digital")
    assert code == 0
    assert summary["tolerance"] == 0.01 and summary["velocity_tolerance"] == 0.05
    assert 1.5 < summary["time_to_converge_s"] < 3.0
    code, one_for_all, _ = run_json(capsys, "cartpole", "--digital", "--tol", "0.01")
    assert one_for_all["velocity_tolerance"] == 0.01
    assert one_for_all["time_to_converge_s"] is None or one_for_all["time_to_converge_s"] > 5.0


def test_help_defaults_are_the_simulations_own():
    assert (cli.DEFAULT_POSITION_TOL, cli.DEFAULT_VELOCITY_TOL) == (sim.DEFAULT_TOLERANCE, sim.DEFAULT_VELOCITY_TOLERANCE)


def test_not_converged_exits_1_with_the_json_on_stdout_and_the_reason_on_stderr(capsys):
    code, summary, err = run_json(capsys, "cartpole", "--gains", "book")
    assert code == 1 and summary["converged"] is False
    assert err.startswith("rtctl: sim cartpole: did not converge: ") and err.count("\n") == 1
    assert "psi = 0" in summary["why"] and "Traceback" not in err


def test_default_gains_are_the_tuned_ones_and_the_output_names_the_file(capsys):
    code, summary, _ = run_json(capsys, "cartpole")
    assert code == 0 and summary["converged"] is True
    assert summary["gains_spec"] == "tuned" and summary["gains_default"] is True
    assert summary["gains"]["source"] == str(tuned_path(plants.get("cartpole")))
    assert main(["sim", "cartpole"]) == 0
    out = capsys.readouterr().out
    assert "tuned (the default): " in out and "cartpole.toml" in out and "--gains book" in out


def test_the_book_gains_say_they_do_not_converge_from_the_book_ic_and_why(capsys):
    assert main(["sim", "cartpole", "--gains", "book"]) == 1
    out = capsys.readouterr().out
    assert "the book's gains (Table 4.11 (k = 1))" in out
    assert "theta=0.1 (the book's initial condition)" in out
    assert "the book's gains do not converge from the book's initial condition" in out
    assert "why          the trajectory meets psi = 0 at t = 1.160 s" in out


def test_a_plant_without_tuned_gains_runs_the_books_and_says_so(capsys):
    code, summary, _ = run_json(capsys, "manipulator", "--duration", "0.1")
    assert summary["gains_spec"] == "book" and summary["gains_default"] is True
    main(["sim", "manipulator", "--duration", "0.1"])
    assert "no tuned gains ship for manipulator" in capsys.readouterr().out


def test_plant_param_runs_another_plant_than_the_controllers_model(capsys):
    _, nominal, _ = run_json(capsys, "cartpole")
    code, heavier, _ = run_json(capsys, "cartpole", "--plant-param", "m=0.1425,M=1.3")
    assert heavier["plant_params"] == {"m": 0.1425, "M": 1.3}
    assert heavier["controller_params"] == {"m": 0.095, "M": 1.12}
    assert heavier["final_state"] != nominal["final_state"]
    assert heavier["peak_abs_state"]["x"] != pytest.approx(nominal["peak_abs_state"]["x"], rel=1e-3)
    assert code == 0
    main(["sim", "cartpole", "--plant-param", "m=0.1425"])
    assert "plant params m=0.1425 kg (the controller's model: m=0.095)" in capsys.readouterr().out


@pytest.mark.parametrize("value,needle", [
    ("q=1", "cartpole has no parameter 'q'; known: M, m, l"),
    ("m=x", "--plant-param 'm=x': 'x' is not a number"),
    ("m", "is not NAME=VALUE"),
])
def test_bad_plant_param_is_one_line_and_exit_2(capsys, value, needle):
    assert main(["sim", "cartpole", "--plant-param", value]) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1


GAINS_FILE = """[controller]
kind = "backstepping"
plant = "cartpole"

[gains]
K1 = [[1.7]]
K2 = [[0.39]]
c1 = 3.0
c2 = 8.6
lambda = 0.0
"""


@pytest.mark.parametrize("extra,message", [
    ("hsat = [-1.0]", "gains.hsat must be one finite value >= 0 (one per actuated coordinate of cartpole), got [-1.0]"),
    ("sat = [0.1, 0.2]", "gains.sat must be one finite value >= 0 (one per actuated coordinate of cartpole), got [0.1, 0.2]"),
    ("hsat = 'a'", "gains.hsat must be a list of numbers, got 'a'"),
    ("hsta = [1.0]", "gains: unknown key 'hsta' (known: K, K1, K2, c1, c2, gamma, hsat, lambda, plant, sat, source)"),
])
def test_a_bad_gains_key_names_the_file_the_table_and_the_key(tmp_path, capsys, extra, message):
    path = tmp_path / "bad.toml"
    path.write_text(GAINS_FILE + extra + "\n")
    assert main(["sim", "cartpole", "--gains", str(path)]) == 2
    # the whole message, its closing quote too (the CLI once stripped quotes off every error)
    assert capsys.readouterr().err == f"rtctl: error: {path}: {message}\n"


def test_a_chain_stages_bad_key_is_named_by_its_stage(tmp_path, capsys):
    path = tmp_path / "chain.toml"
    stage = GAINS_FILE.split("[gains]\n")[1]
    path.write_text('[controller]\nkind = "chain"\nplant = "cartpole"\n\n[[stage]]\n' + stage +
                    "\n[[stage]]\n" + stage.replace("c1 = 3.0", "c1 = 'x'"))
    assert main(["sim", "cartpole", "--gains", str(path)]) == 2
    assert capsys.readouterr().err == f"rtctl: error: {path}: stage 2: c1 must be a number, got 'x'\n"


def test_json_keeps_its_keys(capsys):
    _, summary, _ = run_json(capsys, "cartpole", "--duration", "4")
    for key in ("plant", "controller", "gains", "mode", "digital", "delay_steps", "rate_hz", "duration_s",
                "simulated_s", "initial_state", "tolerance", "converged", "time_to_converge_s", "max_abs_u",
                "max_abs_input", "input_limit", "input_saturated_fraction", "psi_singular_at_s", "stopped",
                "final_state"):
        assert key in summary


def test_cold_start_says_what_it_is_doing(tmp_path, monkeypatch, capsys):
    """An empty kernel cache and no shipped source: the derivation and the compile are
    announced on stderr, not silent."""
    from plants import codegen

    monkeypatch.setenv("RTCTL_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(codegen, "SHIPPED_DIR", tmp_path / "nothing-shipped")
    assert main(["sim", "crane", "--duration", "0.05", "--json"]) == 1  # too short to converge
    err = capsys.readouterr().err
    assert "deriving the crane equations of motion (sympy)" in err
    assert "deriving the control law" in err and "compiling the kernel" in err
    assert "derived, compiled and ran" in err and "later runs load the kernel from the cache" in err
    assert main(["sim", "crane", "--duration", "0.05", "--json"]) == 1
    assert "first run" not in capsys.readouterr().err  # warm: quiet


def test_a_cold_start_on_the_shipped_sources_compiles_without_deriving(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("RTCTL_CACHE_DIR", str(tmp_path / "cache"))
    assert main(["sim", "crane", "--duration", "0.05", "--json"]) == 1
    err = capsys.readouterr().err
    assert "taking the shipped source of the crane equations of motion" in err
    assert "taking the shipped source of the control law" in err and "compiling the kernel" in err
    assert "deriving" not in err and "rtctl: compiled and ran" in err


@pytest.mark.parametrize("plot,needle", [
    ("{tmp}/no-such-dir/x.png", "directory {tmp}/no-such-dir does not exist"),
    ("{tmp}", "is a directory"),
    ("{tmp}/x.txt", "give an image file name"),
    ("{tmp}/file/x.png", "is not a directory"),
])
def test_a_bad_plot_path_is_refused_before_the_run(tmp_path, monkeypatch, capsys, plot, needle):
    (tmp_path / "file").write_text("")

    def no_run(*args, **kwargs):
        raise AssertionError("the simulation ran before the output path was checked")

    monkeypatch.setattr(sim, "run", no_run)
    assert main(["sim", "cartpole", "--plot", plot.format(tmp=tmp_path)]) == 2
    err = capsys.readouterr().err
    assert needle.format(tmp=tmp_path) in err and err.count("\n") == 1 and "Traceback" not in err


def test_digital_runs_the_controller_file_s_filter_as_the_daemon_does(capsys):
    """The crane's file names its own bandwidth ([estimator] accel_noise 0.237): the daemon
    and the certificate run it, and so does `rtctl sim --digital` (it ran 0.1, design_kalman's
    default, which neither does); the book's gains name none and get the daemon's 0.03."""
    import tomllib

    from rtctl.config import DEFAULT_ACCEL_NOISE
    from rtctl.controller.gains import TUNED_DIR

    shipped = tomllib.loads((TUNED_DIR / "crane.toml").read_text())["estimator"]["accel_noise"]
    _, summary, _ = run_json(capsys, "crane", "--gains", "tuned", "--digital", "--duration", "2")
    assert summary["accel_noise"] == shipped != 0.1
    _, book, _ = run_json(capsys, "crane", "--gains", "book", "--digital", "--duration", "2")
    assert book["accel_noise"] == DEFAULT_ACCEL_NOISE
    _, exact, _ = run_json(capsys, "crane", "--gains", "tuned", "--duration", "2")
    assert exact["accel_noise"] is None
