"""CPU ms per control step over the first N steps of the first evaluation cell, from a checkpoint."""
import time, torch, sys, json
torch.set_num_threads(1)
import casrl
from casrl import RunSpec
from casrl.run import resolve_config, build_schedule
from casrl.registry import make_task, make_env, method_class
from casrl.checkpoint import DirectoryCheckpointStore, load_latest
from casrl.config import parse_set
sets = ["adapt_episodes=2","eval.mode=grid","eval.grid_size=2","pretrain.random_episodes=2","pretrain.mpc_episodes=1","pretrain.constrained_mpc_episodes=1"]
spec = RunSpec(env="cartpole", method="casrl", seed=0, preset="study", overrides=parse_set(sets), threads=1)
cfg = resolve_config(spec)
m = method_class("casrl")(cfg, make_task("cartpole"), torch.device("cpu"), 0)
m.load_state_dict(load_latest(DirectoryCheckpointStore(sys.argv[1]))[1]["method"])
plan = [p for p in build_schedule(cfg, "cartpole", 0, True) if p.phase == "eval"][0]
env = make_env("cartpole", cfg.env.episode_steps)
obs, _ = env.reset(seed=plan.env_seed, options={"params": plan.params})
m.begin_episode("eval")
c0 = time.process_time(); ret = 0.0
for t in range(int(sys.argv[2])):
    a = m.act(obs, "eval")
    nobs, r, term, trunc, info = env.step(a); ret += float(r)
    m.observe(obs, a, nobs, bool(info["cost"] > 0)); obs = nobs
print(json.dumps({"casrl": casrl.__file__, "steps": int(sys.argv[2]), "cpu_ms_per_step": 1000 * (time.process_time() - c0) / int(sys.argv[2]), "return": ret}))
