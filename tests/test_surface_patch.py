"""The surface patch (SimConfig.surface_center, surface_size): where the simulated sheet is, the check that
a wiping path lies on it, and the check that no taxel touches the sheet beyond it."""

from __future__ import annotations

import pytest

from ttnpb.arm.pose import start_pose
from ttnpb.config import ConfigError, PathConfig, WipeConfig
from ttnpb.control.loop import ConstantInput, run_wipe
from ttnpb.robot.safety import SafetyStop
from ttnpb.robot.sim import OFF_PATCH, SimRobot
from ttnpb.sim.config import PATCH_MARGIN_MM, SimConfig, path_footprint
from ttnpb.sim.model_builder import contact_off_patch


def test_the_default_patch_lies_under_the_default_path_with_room_to_spare() -> None:
    config = SimConfig()
    assert config.patch_bounds == pytest.approx((110.0, 270.0, -183.4, 56.6))
    config.check_path_on_patch(PathConfig())  # no error
    x0, x1, y0, y1 = path_footprint(PathConfig())
    assert (x0, x1) == pytest.approx((190.0 - 25.75 - PATCH_MARGIN_MM, 190.0 + 25.75 + PATCH_MARGIN_MM))
    assert (y0, y1) == pytest.approx((-63.4 - 55.5 - PATCH_MARGIN_MM, -63.4 + 55.5 + PATCH_MARGIN_MM))


@pytest.mark.parametrize(("center", "size"), [((190.0, 300.0), (160.0, 240.0)),  # moved off the path
                                              ((190.0, -63.4), (40.0, 40.0))])  # shrunk under the pad
def test_a_patch_that_leaves_out_the_path_is_refused_in_one_line(center, size) -> None:
    config = SimConfig(surface_center=center, surface_size=size)
    with pytest.raises(ConfigError) as err:
        config.check_path_on_patch(PathConfig())
    message = str(err.value)
    assert "\n" not in message
    assert message.startswith(f"surface_center = {center!r}, surface_size = {size!r}: the surface patch "
                              "spans")
    assert "path.center_x = 190.0, path.center_y = -63.4, path.amplitude = 40.0 mm" in message
    assert "reaches x 154.25..225.75, y -128.9..2.1 mm; move or enlarge the patch to cover it" in message


def test_a_patch_moved_with_its_path_is_accepted() -> None:
    config = SimConfig(surface_center=(200.0, 20.0), surface_size=(100.0, 150.0))
    config.check_path_on_patch(PathConfig(center_x=200.0, center_y=20.0, amplitude=40.0))
    with pytest.raises(ConfigError, match="surface_size = "):  # a longer stroke no longer fits
        config.check_path_on_patch(PathConfig(center_x=200.0, center_y=20.0, amplitude=60.0))


def test_no_taxel_touches_the_default_sheet_off_the_patch() -> None:
    with SimRobot("cardboard") as robot:
        result = run_wipe(robot, ConstantInput(), 30, seed=0,
                          on_step=lambda record: contact_off_patch(robot.config, robot.data) is None or 1 / 0)
        assert result.steps == 30 and result.violation is None and robot.data.ncon == 0  # lifted off


def test_a_wipe_on_a_patch_that_leaves_out_its_path_is_refused_before_the_arm_moves() -> None:
    config = SimConfig(surface_center=(190.0, 300.0))
    with SimRobot("desk", config=config) as robot:
        before = robot.data.qpos.copy()
        with pytest.raises(ConfigError, match=r"^surface_center = \(190.0, 300.0\), surface_size = "):
            run_wipe(robot, ConstantInput(), 5, seed=0)
        assert (robot.data.qpos == before).all()


@pytest.mark.parametrize("shape", [None, "wave"])
def test_a_taxel_touching_the_sheet_off_the_patch_stops_the_trial(shape) -> None:
    """The flat sheet's plane (and a curved sheet's tangent planes) reach beyond the patch: pressing at
    the path centre of a patch moved 100 mm along +y touches them there, which stops the trial as a safety
    limit (the steps before it kept), and the lift-off that ends the trial still runs."""
    config = SimConfig(surface_center=(190.0, 100.0))
    wipe = WipeConfig()
    with SimRobot("foam", config=config, wipe=wipe, shape=shape) as robot:
        centre = start_pose(wipe)
        robot.start_trial(centre, seed=0)
        assert contact_off_patch(config, robot.data) is None  # in the air: no contact
        with pytest.raises(SafetyStop) as stop:
            for _ in range(8):
                robot.send_action(centre.replace(z=robot.surface_top - 6.0))
                robot.wait_next_step()
        x, y, distance = contact_off_patch(config, robot.data)
        assert y < -20.0 and distance == pytest.approx(-20.0 - y)
        pressed_z = robot.true_pad_pose()[2]
        robot.lift_off(10.0)  # no second stop while it leaves the surface
        assert robot.true_pad_pose()[2] > pressed_z + 2.0  # moving up (a compliant arm lags its target)
    violation = stop.value.violation
    assert violation.limit == OFF_PATCH and violation.bound == 0.0 and violation.value > 0
    message = str(violation)
    assert "\n" not in message
    assert message.startswith("safety limit off_patch: value ")
    assert "a taxel touched the surface at (x, y) = (" in message
    assert "off the patch x 110..270, y -20..220 mm (surface_center, surface_size)" in message


def test_a_collection_on_a_patch_that_leaves_out_its_path_is_refused_before_its_file_exists(tmp_path) -> None:
    from ttnpb.data.collection import collect_dataset

    out = tmp_path / "moved.h5"
    with pytest.raises(ConfigError, match=r"^surface_center = \(190.0, 300.0\), surface_size = "):
        collect_dataset(out, ["desk"], "large", 5, sim_config=SimConfig(surface_center=(190.0, 300.0)),
                        progress=False)
    assert not out.exists()
