"""The game: a ViZDoom scenario as a gymnasium environment (:mod:`common.env.doom`) and the paper's
state pipeline (:mod:`common.env.preprocess`). Torch-free.

Importing the package registers the gymnasium ids (``ncpdoom/DoomBasic-v0`` ...), as importing
:mod:`common.env.doom` does. The names
in :data:`MOVED`, imported from ``common.env`` itself, resolve with a warning that names their home.
"""

from common import moved
from common.env import doom  # noqa: F401  (registers the gymnasium ids)

MOVED = {
    "BUTTONS": "common.env.doom:BUTTONS",
    "DoomBasicEnv": "common.env.doom:DoomEnv",
    "DoomEnv": "common.env.doom:DoomEnv",
    "ENV_ID": "common.env.doom:ENV_ID",
    "ENV_IDS": "common.env.doom:ENV_IDS",
    "EnvStartError": "common.env.doom:EnvStartError",
    "MONSTER": "common.env.doom:MONSTER",
    "SCENARIO": "common.env.doom:SCENARIO",
    "add_pixel_noise": "common.env.preprocess:add_pixel_noise",
    "env_id": "common.env.doom:env_id",
    "monster_geometry": "common.env.doom:monster_geometry",
    "noise_spec": "common.env.doom:noise_spec",
    "one_hot_buttons": "common.env.doom:one_hot_buttons",
    "resize_area": "common.env.preprocess:resize_area",
    "rgb_to_gray": "common.env.preprocess:rgb_to_gray",
}

__getattr__ = moved.attribute_finder(__name__, MOVED)
