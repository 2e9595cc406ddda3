"""CPU ms per update of g (CASRL.train_g) at the study preset on 12 synthetic 200-step episodes; run once per code tree, interleaved."""
import sys, time, torch
torch.set_num_threads(1)
from casrl import RunSpec
from casrl.run import resolve_config
from casrl.registry import make_task
from casrl.methods.casrl import CASRL
from casrl.buffer import Episode
cfg = resolve_config(RunSpec(env="cartpole", method="casrl", preset="study"))
task = make_task("cartpole")
m = CASRL(cfg, task, torch.device("cpu"), 0)
g = torch.Generator().manual_seed(0)
eps = []
for i in range(12):
    T = 200
    e = Episode(torch.randn(T, task.obs_dim, generator=g), torch.randn(T, task.action_dim if hasattr(task,'action_dim') else 1, generator=g), torch.randn(T, task.obs_dim, generator=g), torch.rand(T, generator=g) < 0.05)
    e.extras["x"] = torch.randn(T, m.in_dim, generator=g); e.extras["y"] = torch.randn(T, task.obs_dim, generator=g)*0.3
    eps.append(e)
n = int(sys.argv[1]) if len(sys.argv) > 1 else 20
m.train_g(eps, 3)
c0 = time.process_time(); w0 = time.perf_counter()
info = m.train_g(eps, n)
print("train_g ms/update cpu %.1f wall %.1f" % ((time.process_time()-c0)/n*1000, (time.perf_counter()-w0)/n*1000), info)
if len(sys.argv) > 2:
    from torch.profiler import profile, ProfilerActivity
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        m.train_g(eps, 10)
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25))
