"""Stand-ins for launch and launch_ros (not on PyPI) that record what a launch file builds.

`fake_launch_modules(repo)` returns {module name: module} to put into sys.modules before the
launch file is executed; every action is an `Action` keeping its args and kwargs. Imports
nothing heavy, so a subprocess can use it to see what the launch file itself imports.
"""

from __future__ import annotations

import types
from pathlib import Path
from typing import Any

__all__ = ["fake_launch_modules"]


def fake_launch_modules(repo: Path) -> dict[str, types.ModuleType]:
    """The stand-in modules; the ament share directory of every package is `repo`."""

    class Action:
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            self.args, self.kwargs = args, kwargs

    class LaunchConfiguration(Action):
        def perform(self, context: Any) -> str:
            return context.launch_configurations[self.args[0]]

    modules = (
        "launch",
        "launch.actions",
        "launch.conditions",
        "launch.events",
        "launch.substitutions",
        "launch_ros",
        "launch_ros.actions",
        "launch_ros.event_handlers",
        "launch_ros.events",
        "launch_ros.events.lifecycle",
    )
    mods = {name: types.ModuleType(name) for name in modules}
    mods["launch"].LaunchDescription = Action
    for name in (
        "DeclareLaunchArgument",
        "EmitEvent",
        "OpaqueFunction",
        "RegisterEventHandler",
        "SetEnvironmentVariable",
    ):
        setattr(mods["launch.actions"], name, type(name, (Action,), {}))
    mods["launch.conditions"].IfCondition = Action
    mods["launch.events"].matches_action = lambda action: ("matches", action)
    mods["launch.substitutions"].LaunchConfiguration = LaunchConfiguration
    mods["launch_ros.actions"].Node = type("Node", (Action,), {})
    mods["launch_ros.actions"].LifecycleNode = type("LifecycleNode", (Action,), {})
    mods["launch_ros.event_handlers"].OnStateTransition = type("OnStateTransition", (Action,), {})
    mods["launch_ros.events.lifecycle"].ChangeState = type("ChangeState", (Action,), {})
    ament = types.ModuleType("ament_index_python.packages")
    ament.get_package_share_directory = lambda pkg: str(repo)
    mods["ament_index_python.packages"] = ament
    return mods
