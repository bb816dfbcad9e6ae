"""Seeing an episode: an animated GIF of the character and its muscles (issue 6, section 3).

    draw     one frame of a live simulation: the body by PyBullet's TinyRenderer, each muscle on top as
             its routed polyline (white -> red, wider with activation), the camera, captions
    gif      re-simulating episodes through deficit.sim (run_episode with a frame callback) and
             writing the GIF (one episode, or two side by side)
    stored   finding a stored episode's full config in a results directory (read only)
"""
