"""Single-path subsets of the rig config for the commands that run one path: `glovity hand run`
(glove -> RH56 with the haptics back) and `glovity wrench run` (FT300 -> forearm). Each builds the rig
config the runtime runs, from the command's flags; `--twin` is `[twin] kind = "devices"` (each device's
twin in this process)."""

from __future__ import annotations

from glovity.config import to_mapping


def hand_run_config(
    glove_port: str | None,
    hand_port: str | None,
    hand_id: int = 1,
    baud: int = 115200,
    twin: bool = False,
    hand_object: str = "cylinder",
    path_config=None,
    source: str = "glovity hand run",
):
    """The rig config of `glovity hand run` (path_config: a HandPathConfig, already checked)."""
    from glovity.runtime.rig_config import rig_config_from_mapping

    data: dict = {
        "rig": {"name": "glove -> RH56 hand"},
        "glove": {"port": "twin" if twin else glove_port},
        "hand": {"port": "twin" if twin else hand_port, "hand_id": hand_id, "baud": baud},
    }
    if path_config is not None:
        data["hand"]["path"] = to_mapping(path_config)
    if twin:
        data["twin"] = {"kind": "devices", "operator": "none", "hand_object": hand_object, "glove_motion": "demo"}
    return rig_config_from_mapping(data, source)
