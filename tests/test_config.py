"""PipelineConfig from presets, files and the command line: one validated config, clear one-line errors."""

import pytest
from typer.testing import CliRunner

from mapping.cli import _pipeline_config, app
from mapping.pipeline import PipelineConfig, presets


def test_every_preset_validates_and_the_livox_one_is_finer_and_shorter():
    assert presets() == ["kitti-hdl64", "livox", "ouster"]
    configs = {name: PipelineConfig.load(name) for name in presets()}
    assert configs["kitti-hdl64"] == PipelineConfig()  # MapMOS's settings are the defaults
    livox = configs["livox"].odometry
    assert (livox.voxel_size, livox.max_range, livox.min_range, livox.deskew) == (0.25, 50.0, 1.0, False)
    assert configs["ouster"].odometry.deskew


def test_options_and_set_lay_over_a_preset_and_a_file(tmp_path):
    (tmp_path / "c.yaml").write_text("tsdf:\n  voxel_size: 0.2\n")
    config = _pipeline_config(
        str(tmp_path / "c.yaml"), {"data.n_scans": 5, "mos.workers": None}, ["belief.voxel_size=0.5"]
    )
    assert (config.tsdf.voxel_size, config.data.n_scans, config.mos.workers, config.belief.voxel_size) == (
        0.2,
        5,
        2,
        0.5,
    )
    livox = _pipeline_config("livox", {}, ["outputs.checkpoint_every=null", "outputs.tile_size=25.6"])
    assert livox.odometry.voxel_size == 0.25 and livox.outputs.checkpoint_every is None
    assert livox.outputs.tile_size == 25.6


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--set", "tsdf.voxel=0.2"], "error: tsdf.voxel: no such setting (tsdf has voxel_size, sdf_trunc,"),
        (["--set", "voxel=0.2"], "error: voxel: no such setting (sections: data, odometry, mos"),
        (["--set", "tsdf.voxel_size"], "error: --set tsdf.voxel_size: expected SECTION.FIELD=VALUE"),
        (["--set", "tsdf.voxel_size=-1"], "error: tsdf.voxel_size: Input should be greater than 0"),
        (["--config", "velodyne"], "error: velodyne: neither a config file nor a preset (kitti-hdl64, livox, ouster)"),
    ],
)
def test_bad_settings_are_one_line_errors(tmp_path, args, message):
    result = CliRunner().invoke(app, ["run", str(tmp_path), "--out", str(tmp_path / "out"), *args])
    assert result.exit_code == 1
    assert result.stderr.startswith(message) and result.stderr.count("\n") == 1
    assert not (tmp_path / "out").exists()
