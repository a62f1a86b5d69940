# Pendulum-v1: 200-step episodes, reward in [-16.3, 0] per step, continuous torque in [-2, 2]
# (TanhNormal actor); threshold -200 per episode.
env_id: Pendulum-v1
frames: 200000
seeds: [0, 1, 2]
threshold: -200.0
# cos, sin of the angle, angular velocity (|w| <= 8)
obs_scale: [1.0, 1.0, 8.0]
# every learner sees reward / 10 (value targets of order 10, not 100); returns reported unscaled
reward_scale: 0.1
