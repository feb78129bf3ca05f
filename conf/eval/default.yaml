# Evaluation on the val episodes (navllm/eval).
split: val
episodes: ${sim.splits.val.episodes}
num_envs: 8                 # envs on the vector env (several per process); results do not depend on it
block_size: 10              # episodes per block: intermediate success is reported per block
deterministic: false        # IL / RL / RL_Ft sample their action (seeded by `seed`), as habitat-baselines'
                            # evaluation (PIRLNav's) does; argmax traps BC policies in turn-bump loops
                            # (IL small: 0.775 sampled vs 0.400 argmax). NavLLM variants always take
                            # the most likely action (the paper); SemExp is deterministic anyway.
max_steps: ${sim.max_steps}  # episode step limit (500, as Habitat); tests lower it to stay fast
