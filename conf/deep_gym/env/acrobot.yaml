# Acrobot-v1: 500-step episodes, reward -1 per step until the tip reaches the line; the
# threshold -100 is gymnasium's reward_threshold.
env_id: Acrobot-v1
frames: 150000
seeds: [0, 1, 2]
threshold: -100.0
# cos/sin of both joints, then the joint velocities (|w1| <= 4 pi, |w2| <= 9 pi)
obs_scale: [1.0, 1.0, 1.0, 1.0, 12.6, 28.3]
reward_scale: 1.0
