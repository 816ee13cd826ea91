"""torquematch.index: the offline side. Motions, physics, features and the torque index.

Data flows one way: files -> motion -> kinematics -> landmarks -> body ->
dynamics -> features -> store/search. Nothing here imports ``stream``.
"""
