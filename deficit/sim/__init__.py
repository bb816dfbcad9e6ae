"""One episode: the simulation loop and what it records.

    episode   run_episode(config) -> EpisodeResult: clip + policy + strength profile through the
              muscles in PyBullet, with the recorder judging survival and achievement
    records   EpisodeConfig (everything an episode needs; its id), EpisodeResult, EpisodeTraces
"""
