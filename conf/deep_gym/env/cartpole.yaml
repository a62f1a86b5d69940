# CartPole-v1: 500-step episodes, reward 1 per step; solved at 475 (gymnasium's threshold).
env_id: CartPole-v1
frames: 100000
seeds: [0, 1, 2, 3, 4]
threshold: 475.0
# cart position, cart velocity, pole angle, pole angular velocity (termination at |x| 2.4,
# |angle| 0.21 rad): the scale of the estimators' random-feature critic
obs_scale: [2.4, 3.0, 0.21, 3.5]
reward_scale: 1.0
