"""envs.params: env parameters from keyword arguments, with one-line errors naming the fix."""

import pytest

from envs.errors import EnvConfigError, EnvError, InvalidActionError, MissingEngineError
from envs.layout import LayoutError
from envs.nav2d import SafeNav2DEnv, SafeNav2DParams, build_params
from envs.params import params_from_kwargs


def test_an_unknown_name_is_refused_with_the_valid_ones():
    with pytest.raises(EnvConfigError) as raised:
        build_params(num_obstacle=3, colour="red")
    message = str(raised.value)
    assert message.startswith(
        "unknown config key(s) colour, num_obstacle for SafeNav2DParams; valid keys: a_r, b_r, "
    )
    assert "num_obstacles" in message and "\n" not in message


def test_strings_are_read_as_json_and_converted_to_the_field_type():
    params = build_params(world_size="20", num_obstacles="20", random_goal="true",
                          goal="[10, 11]", dt="0.05")
    assert params == build_params(world_size=20.0, num_obstacles=20, random_goal=True,
                                  goal=(10.0, 11.0), dt=0.05)
    assert type(params.world_size) is float and params.goal == (10.0, 11.0)


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        ({"num_obstacles": "2.5"}, "SafeNav2DParams.num_obstacles expects int, got '2.5'"),
        ({"random_goal": "1"}, "SafeNav2DParams.random_goal expects bool, got '1'"),
        ({"v_max": "fast"}, "SafeNav2DParams.v_max expects float, got 'fast'"),
        ({"goal": "[1, true]"}, "SafeNav2DParams.goal expects a list of float (JSON, e.g. [1, 2])"),
        ({"goal": "[1, 2, 3]"}, "SafeNav2DParams.goal expects a list of float"),
    ],
)
def test_a_string_of_the_wrong_type_is_refused(setting, message):
    with pytest.raises(EnvConfigError) as raised:
        build_params(**setting)
    assert str(raised.value).startswith(message)


def test_the_class_checks_pass_as_they_are_and_other_failures_name_the_class():
    with pytest.raises(EnvConfigError) as raised:
        SafeNav2DEnv(w_max=40.0)
    assert str(raised.value) == "w_max * dt must be < pi, got 4.0"
    with pytest.raises(LayoutError, match="^obstacle_keepout must be >= 0"):
        build_params(obstacle_keepout=-1.0, num_obstacles=0)
    with pytest.raises(EnvConfigError, match="^invalid SafeNav2DParams: .*NoneType"):
        build_params(world_size=None)


def test_params_start_from_a_given_object_and_non_strings_pass_unconverted():
    base = SafeNav2DParams(num_obstacles=4)
    assert build_params(base, lidar_rays=8) == SafeNav2DParams(num_obstacles=4, lidar_rays=8)
    assert params_from_kwargs(SafeNav2DParams, {"world_size": 15}).world_size == 15


def test_every_env_error_is_one_family():
    for error in (EnvConfigError, InvalidActionError, MissingEngineError, LayoutError):
        assert issubclass(error, EnvError)
    assert issubclass(EnvConfigError, ValueError) and issubclass(InvalidActionError, ValueError)
