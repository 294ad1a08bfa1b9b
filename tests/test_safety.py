"""Safe runs and readable logs: checkpoints load with ``weights_only=True`` (a malicious pickle is refused
before it runs, with one line naming the file), what training saves passes that loader, and progress
bars are drawn only on a terminal, so a redirected log holds no carriage returns."""
from __future__ import annotations

import io
import os

import numpy as np
import pyro
import pyro.distributions as dist
import pytest
import torch

from bnsp_pyro.errors import DataError, cli_errors
from bnsp_pyro.io import check_plain, load_checkpoint, progress_bar, save_atomic
from inference.fit import Checkpoint, PhaseSpec, fit

pytestmark = pytest.mark.filterwarnings("ignore:.*requires_grad=False", "ignore:Detected pickle protocol")


class _Payload:
    """Runs ``touch <marker>`` when unpickled by a loader that executes pickles."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


@pytest.fixture
def evil(tmp_path):
    """A ``checkpoint.pt`` whose model entry is a pickle that creates ``pwned`` when loaded unsafely."""
    marker = tmp_path / "pwned"
    path = tmp_path / "run" / "checkpoint.pt"
    path.parent.mkdir()
    torch.save({"phases": {}, "extra": {}, "model": _Payload(marker)}, path)
    assert not marker.exists()
    return path, marker


def _one_line(msg: str) -> str:
    assert "\n" not in msg and "\r" not in msg, msg
    return msg


def test_a_malicious_checkpoint_is_refused_before_it_runs(evil):
    path, marker = evil
    with pytest.raises(DataError) as exc:
        load_checkpoint(path)
    msg = _one_line(str(exc.value))
    assert msg.startswith(f"{path}: refused to load: it holds Python objects other than tensors"), msg
    assert "system" in msg  # the offending global is named
    assert not marker.exists()


def test_the_training_checkpoint_refuses_it_too_and_a_cli_prints_one_line(evil, capsys):
    path, marker = evil
    module = torch.nn.Linear(2, 2)
    before = {k: v.clone() for k, v in module.state_dict().items()}

    @cli_errors
    def main(argv=None):  # what a CLI that opens a shared run does
        Checkpoint(path, module)

    with pytest.raises(SystemExit) as exc:
        main([])
    assert exc.value.code != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {path}: refused to load"), err
    assert not marker.exists()
    assert all(torch.equal(v, before[k]) for k, v in module.state_dict().items())


def test_broken_files_fail_with_one_line_naming_the_file(tmp_path):
    good = tmp_path / "good.pt"
    torch.save({"model": {"w": torch.ones(3)}}, good)
    data = good.read_bytes()
    cases = {
        "missing.pt": (None, "no such checkpoint file"),
        "truncated.pt": (data[: len(data) // 2], "truncated or corrupt"),
        "empty.pt": (b"", "truncated or corrupt"),
        "text.pt": (b"hello, not a checkpoint\n", "not a PyTorch checkpoint"),
        "zipjunk.pt": (b"PK\x03\x04 partial", "truncated or corrupt"),
    }
    for name, (content, words) in cases.items():
        path = tmp_path / name
        if content is not None:
            path.write_bytes(content)
        with pytest.raises(DataError) as exc:
            load_checkpoint(path)
        msg = _one_line(str(exc.value))
        assert msg.startswith(f"{path}: ") and words in msg, (name, msg)
    listed = tmp_path / "list.pt"
    torch.save([torch.ones(1)], listed)
    with pytest.raises(DataError, match="not a dict"):
        load_checkpoint(listed)
    with pytest.raises(DataError, match="is a directory"):
        load_checkpoint(tmp_path)


def test_a_checkpoint_of_another_model_fails_with_one_line(tmp_path):
    path = tmp_path / "c.pt"
    Checkpoint(path, torch.nn.Linear(2, 2)).save("phase1", {"step": 1, "done": False})
    with pytest.raises(DataError) as exc:
        Checkpoint(path, torch.nn.Linear(3, 2))
    msg = _one_line(str(exc.value))
    assert msg.startswith(f"{path}: its model parameters do not fit this model"), msg
    save_atomic({"something": 1}, path)
    with pytest.raises(DataError, match="not a bnsp-pyro training checkpoint"):
        Checkpoint(path, torch.nn.Linear(2, 2))


def test_save_atomic_refuses_values_the_safe_loader_would_refuse(tmp_path):
    path = tmp_path / "c.pt"
    for bad in ({"x": np.float64(1.0)}, {"x": [np.zeros(2)]}, {"x": object()}, {("a", 1): 1}):
        with pytest.raises(TypeError):
            save_atomic(bad, path)
        assert not path.exists() and not list(tmp_path.iterdir())
    ok = {"t": torch.ones(2), "n": [1, 2.5, None, True, "s"], "tup": (torch.zeros(1), 3), "size": torch.Size([2]),
          "dtype": torch.float32, 0: {"nested": torch.arange(3)}}
    check_plain(ok)
    save_atomic(ok, path)
    back = load_checkpoint(path)
    assert back["n"] == ok["n"] and back["size"] == ok["size"] and torch.equal(back[0]["nested"], torch.arange(3))


def _tiny_phase(num_steps=6, **kw):
    """A Pyro model with a module, a ``pyro.param`` and a latent: what a phase's state is made of."""
    pyro.set_rng_seed(0)
    net = torch.nn.Linear(2, 1)
    x, y = torch.randn(16, 2), torch.randn(16)

    def model(_):
        pyro.module("net", net)
        z = pyro.sample("z", dist.Normal(0.0, 1.0))
        pyro.sample("y", dist.Normal(net(x).squeeze(-1) + z, 1.0).to_event(1), obs=y)

    def guide(_):
        loc = pyro.param("z_loc", torch.tensor(0.0))
        pyro.sample("z", dist.Normal(loc, 0.5))

    spec = PhaseSpec("phase1", model, guide, [("all",)], 0.01, lambda step: None,
                     lambda: {"score": float(net.weight.norm()), "val_ade": float(net.bias.abs())},
                     num_steps=num_steps, eval_every=2, checkpoint_every=1, **kw)
    return net, spec


def test_what_fit_saves_loads_with_weights_only_and_resumes(tmp_path):
    net, spec = _tiny_phase(num_steps=4)
    path = tmp_path / "checkpoint.pt"
    fit(net, spec, Checkpoint(path, net), lambda *g: None, log=lambda *a: None, progress=False)
    state = torch.load(path, map_location="cpu", weights_only=True)  # PyTorch's restricted unpickler itself
    st = state["phases"]["phase1"]
    assert st["done"] and st["step"] == 4 and st["optim"] and isinstance(st["rng_torch"], torch.Tensor)
    check_plain(state)

    net2, spec2 = _tiny_phase(num_steps=4)
    again = fit(net2, spec2, Checkpoint(path, net2), lambda *g: None, log=lambda *a: None, progress=False)
    assert again["step"] == 4  # the finished phase is recognised from the safe load
    assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), net2.state_dict().values()))


class _FakeTerminal(io.StringIO):
    def isatty(self):
        return True


def _fit_with_stderr(monkeypatch, path, stream, progress=True) -> tuple[str, list[str]]:
    """A fresh 6-step phase (checkpoint ``path``) with ``sys.stderr`` = ``stream``: (stderr, logged lines)."""
    monkeypatch.setattr("sys.stderr", stream)
    lines = []
    net, spec = _tiny_phase(num_steps=6)
    fit(net, spec, Checkpoint(path, net), lambda *g: None, log=lines.append, progress=progress)
    monkeypatch.undo()
    return stream.getvalue(), lines


def test_a_log_that_is_not_a_terminal_gets_status_lines_and_no_carriage_returns(monkeypatch, tmp_path):
    err, lines = _fit_with_stderr(monkeypatch, tmp_path / "log.pt", io.StringIO())  # isatty() is False, like a file or pipe
    assert "\r" not in err
    assert not any("\r" in ln or "\n" in ln for ln in lines)
    status = [ln for ln in lines if ln.startswith("[phase1] step ")]
    assert [ln.split()[2] for ln in status] == ["2/6", "4/6", "6/6"], lines  # one per validation
    assert "elbo " in status[0] and "val_ade " in status[0] and status[0].endswith(" s)")
    # the control: on a terminal the bar is drawn (with carriage returns) and no status lines are logged
    err, lines = _fit_with_stderr(monkeypatch, tmp_path / "tty.pt", _FakeTerminal())
    assert "\r" in err and "phase1" in err
    assert not any(ln.startswith("[phase1] step ") for ln in lines)


def test_progress_bar_needs_both_the_flag_and_a_terminal(monkeypatch):
    monkeypatch.setattr("sys.stderr", _FakeTerminal())
    assert not progress_bar(range(3), True).disable
    assert progress_bar(range(3), False).disable
    assert progress_bar(range(3), True, disable=True).disable
    monkeypatch.setattr("sys.stderr", io.StringIO())
    bar = progress_bar(range(3), True, desc="x")
    assert bar.disable and list(bar) == [0, 1, 2]
    monkeypatch.setattr("sys.stderr", None)  # e.g. pythonw, a closed stream
    assert progress_bar(total=3).disable


def test_no_module_loads_a_checkpoint_unsafely():
    """Every ``torch.load`` of the package, its benchmarks and tests runs with ``weights_only=True`` (through
    ``load_checkpoint`` or explicitly): an unrestricted unpickler runs whatever a shared run holds."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    unsafe = re.compile(r"weights_only\s*=\s*" + "False")
    for sub in ("bnsp_pyro", "models", "inference", "benchmarks", "tests", "notebooks"):
        for f in (root / sub).rglob("*.py"):
            assert not unsafe.search(f.read_text()), f
