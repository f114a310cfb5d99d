"""The paper's four tasks as registered Gymnasium environments: ``gymnasium.make("mboa/CartPole-v0")``.

======================  ==========================================  =================
id                      Env                                         max_episode_steps
======================  ==========================================  =================
``mboa/CartPole-v0``    ``mboa.sims.cartpole.CartPoleEnv``          1000
``mboa/MountainCar-v0`` ``mboa.sims.mountain_car.MountainCarEnv``   400
``mboa/Arm3Link-v0``    ``mboa.sims.arm.ArmEnv``                    100
``mboa/Acrobot-v0``     ``mboa.sims.acrobot.AcrobotEnv``            500
======================  ==========================================  =================

``max_episode_steps`` is each task's ``HORIZON``, the horizon of its study preset (``model.horizon``). The
Envs end their episodes at their horizon themselves (cart-pole pays its horizon reward there), so the
``TimeLimit`` that ``gymnasium.make`` adds truncates on the same step; to change the episode length pass the
task's own ``horizon=`` (``gymnasium.make("mboa/CartPole-v0", horizon=200)``), not only
``max_episode_steps=``, which would cut episodes short without their horizon reward.

Gymnasium 1.x loads no plugins (the ``gymnasium.envs`` entry-point group of Gymnasium 0.26-0.29 is gone
since 1.0), so the ids exist once ``mboa.sims`` is imported: ``import mboa.sims`` first, or name the module in
the id, ``gymnasium.make("mboa.sims:mboa/CartPole-v0")``, which Gymnasium imports before looking the id up.
``mboa.sims`` registers them on import (``register_envs``).
"""

from __future__ import annotations

import importlib

# task name (mboa.sims.TASKS) -> Gymnasium id. The arm's id says what the module does ("the 3-link planar
# arm"); Gymnasium's own names of that kind (Reacher) are MuJoCo arms with other dynamics.
GYM_IDS = {
    "cartpole": "mboa/CartPole-v0",
    "mountain_car": "mboa/MountainCar-v0",
    "arm": "mboa/Arm3Link-v0",
    "acrobot": "mboa/Acrobot-v0",
}


def register_envs() -> list[str]:
    """Register every task's Env with Gymnasium under its id in ``GYM_IDS`` (an id already registered is
    left as it is); returns the ids."""
    import gymnasium

    from mboa.sims import TASKS

    for task, env_id in GYM_IDS.items():
        if env_id in gymnasium.registry:
            continue
        module_name, env_name = TASKS[task]
        horizon = importlib.import_module(module_name).HORIZON
        gymnasium.register(id=env_id, entry_point=f"{module_name}:{env_name}", max_episode_steps=horizon)
    return list(GYM_IDS.values())
