"""One episode: the simulation loop and what it records.

    episode   run_episode(config) -> EpisodeResult: clip + policy + strength profile through the
              muscles in PyBullet, with the recorder judging survival and achievement
    outcome   the only outcome rules: fall (and its height per character), tracking lost, flights,
              the verdict (survived, achieved, success); the Recorder that applies them
    torque_only  run_torque_only(layer, ...): a layer's torques applied directly, nothing else
              (a validation tool for trajectory layers), judged by the same rules
    records   EpisodeConfig (everything an episode needs; its id), EpisodeResult, EpisodeTraces
"""
