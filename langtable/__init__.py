"""langtable: Language-Table in pure Python (pymunk physics, OpenCV rendering, Gymnasium API).

`import langtable` registers the Gymnasium id `langtable/LanguageTable-v0`.
"""

from gymnasium.envs.registration import register, registry

ENV_ID = "langtable/LanguageTable-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="langtable.env:LanguageTableEnv", max_episode_steps=None)

__version__ = "0.1.0"
