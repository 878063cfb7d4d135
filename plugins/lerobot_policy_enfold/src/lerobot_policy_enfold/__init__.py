"""LeRobot policy plugin: `--policy.type=enfold --policy.control_dir=RUN_DIR/control`.

Importing the package registers the config under the name "enfold" (LeRobot imports installed lerobot_policy_*
distributions itself); `get_policy_class("enfold")` finds `EnfoldPolicy` in the sibling modeling module and
`make_enfold_pre_post_processors` in the processor module, by LeRobot's naming convention.
"""

from .configuration_enfold import EnfoldConfig

__all__ = ["EnfoldConfig"]
