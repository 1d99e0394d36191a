"""LeRobot plugin for WorldDiT policies (`--policy.type=worlddit`, or `--policy.path=DIR` of a folder written by
`worlddit export-lerobot`). LeRobot imports this package because its distribution is named `lerobot_policy_*`;
importing it registers the config, and LeRobot finds `WorldDiTPolicy` in `modeling_worlddit` and
`make_worlddit_pre_post_processors` in `processor_worlddit` by its naming rules. It needs this project's code
installed beside it (docs/LEROBOT.md)."""

from lerobot_policy_worlddit.configuration_worlddit import WorldDiTConfig

__all__ = ["WorldDiTConfig"]
