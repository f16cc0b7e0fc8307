"""The study's robot: its geometry (:mod:`~tripod.robot.geometry`), mesh generation
(:mod:`~tripod.robot.meshgen`), the leg and robot scenes on the floor
(:mod:`~tripod.robot.scenes`), the platform pose read-out (:mod:`~tripod.robot.pose`), the
scripted gait and its tuned parameters (:mod:`~tripod.robot.gait`, ``gaits/*.json``) and
animations (:mod:`~tripod.robot.video`). Built on :mod:`tripod.fem`; nothing here knows about
RL."""
