import pytest

from twin.config import ConfigError, load_config
from twin.learn.train import TrainConfig


def test_extends_merges_tables_and_replaces_arrays(tmp_path):
    (tmp_path / "base.toml").write_text(
        'out_dir = "runs/base"\n[optim]\nsteps = 10\nlr = 0.002\n'
        '[[data.sources]]\npath = "a"\n[[data.sources]]\npath = "b"\n')
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "child.toml").write_text(
        'extends = "../base.toml"\nout_dir = "runs/child"\n[optim]\nsteps = 20\n[[data.sources]]\npath = "c"\n')
    (tmp_path / "grandchild.toml").write_text('extends = "sub/child.toml"\n[optim]\nema_decay = 0.9\n')
    c = load_config(TrainConfig, tmp_path / "grandchild.toml")
    assert c.out_dir == "runs/child" and c.optim.steps == 20 and c.optim.lr == 0.002 and c.optim.ema_decay == 0.9
    assert [s.path for s in c.data.sources] == ["c"]


def test_extends_errors_name_the_file(tmp_path):
    (tmp_path / "a.toml").write_text('extends = "b.toml"\n')
    (tmp_path / "b.toml").write_text('extends = "a.toml"\n')
    with pytest.raises(ConfigError, match="extends itself"):
        load_config(TrainConfig, tmp_path / "a.toml")
    (tmp_path / "c.toml").write_text('extends = "missing.toml"\n')
    with pytest.raises(ConfigError, match="missing.toml: cannot read"):
        load_config(TrainConfig, tmp_path / "c.toml")
    (tmp_path / "d.toml").write_text('extends = 3\n')
    with pytest.raises(ConfigError, match="d.toml: field 'extends'"):
        load_config(TrainConfig, tmp_path / "d.toml")
