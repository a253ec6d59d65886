"""twin.sim — the PyBullet dragging scene: ``World``, scene/world configs, the paper's objects.

    from twin.sim import World, SceneConfig
    with World() as w:
        w.reset(seed=0, scene=SceneConfig(object="sponge", yaw_deg=45))
        w.set_leader_targets(q); w.step_control(); state = w.privileged_state()
"""
from twin.sim.config import ORIENTATIONS_DEG, RandomizationConfig, SceneConfig, WorldConfig
from twin.sim.objects import ObjectSpec, ObjectSpecError, list_objects, load_object_spec

__all__ = ["ORIENTATIONS_DEG", "RandomizationConfig", "SceneConfig", "WorldConfig", "ObjectSpec", "ObjectSpecError",
           "list_objects", "load_object_spec", "World", "ObjectBody", "SimulationDiverged", "check_determinism", "DeterminismReport"]


def __getattr__(name):  # lazy: importing twin.sim must not start pybullet
    if name in ("World", "ObjectBody", "SimulationDiverged"):
        from twin.sim import world

        return getattr(world, name)
    if name in ("check_determinism", "DeterminismReport"):
        from twin.sim import determinism

        return getattr(determinism, name)
    raise AttributeError(name)
