"""fit resumes only the same run: same TrainConfig, same data fingerprint."""

import pytest
import torch
from torch import nn

from trnet.errors import ResumeError
from trnet.training.loop import TrainConfig, fit


def run(out, fingerprint="data-A", resume=True, allow_extend=False, **cfg):
    torch.manual_seed(0)
    model = nn.Linear(2, 1)
    xs = torch.randn(8, 2, generator=torch.Generator().manual_seed(0))

    def batches(epoch, rank, world):
        return [xs[i:i + 4] for i in range(0, 8, 4)]

    def loss(m, x):
        return {"total": m(x).pow(2).mean()}

    tcfg = TrainConfig(**{"epochs": 2, "batch_size": 4, **cfg})
    fit(model, loss, batches, 2, out, tcfg, progress=False, resume=resume,
        data_fingerprint=fingerprint, allow_extend=allow_extend)
    return model


def test_same_run_resumes(tmp_path, capsys):
    a = run(tmp_path)
    b = run(tmp_path)  # finished: resumes and trains nothing
    assert "resumed" in capsys.readouterr().out
    assert torch.equal(a.weight, b.weight)


def test_issue_case_other_data_more_epochs_other_lr_is_refused(tmp_path):
    """A finished run rerun with another cache, more epochs and lr 0.1 silently 'resumed'."""
    run(tmp_path, epochs=2)
    with pytest.raises(ResumeError) as e:
        run(tmp_path, fingerprint="data-B", epochs=3, lr=0.1)
    msg = str(e.value)
    assert "train_state.safetensors" in msg and "--no-resume" in msg and "--extend" in msg
    assert "epochs: 2 recorded, 3 now" in msg and "lr: 0.0005 recorded, 0.1 now" in msg
    assert "data fingerprint: data-A recorded, data-B now" in msg


@pytest.mark.parametrize("change", [{"lr": 0.1}, {"seed": 3}, {"batch_size": 2},
                                    {"weight_decay": 0.0}, {"fingerprint": "data-B"},
                                    {"fingerprint": None}])
def test_each_difference_is_refused(tmp_path, change):
    run(tmp_path)
    with pytest.raises(ResumeError):
        run(tmp_path, **change)


def test_extend_on_purpose(tmp_path):
    run(tmp_path, epochs=2)
    with pytest.raises(ResumeError, match="epochs: 2 recorded, 4 now"):
        run(tmp_path, epochs=4)
    extended = run(tmp_path, epochs=4, allow_extend=True)
    assert (tmp_path / "log" / "epoch-003.json").is_file()
    with pytest.raises(ResumeError, match="lr"):  # extending allows more epochs, nothing else
        run(tmp_path, epochs=6, lr=0.1, allow_extend=True)
    with pytest.raises(ResumeError, match="epochs: 4 recorded, 3 now"):  # fewer is not more
        run(tmp_path, epochs=3, allow_extend=True)
    fresh = run(tmp_path, epochs=4, resume=False, lr=0.1)  # --no-resume starts over
    assert not torch.equal(fresh.weight, extended.weight)


def test_a_state_without_fingerprint_resumes_with_a_warning(tmp_path, capsys):
    run(tmp_path, fingerprint=None)
    run(tmp_path, fingerprint="data-A")
    assert "records no data fingerprint" in capsys.readouterr().out
