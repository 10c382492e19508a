"""Probe: what the ceiling's plans do on move_slider_right when half of each plan is executed."""
import sys, numpy as np
from patchalign.apps.evaluate import calvin_eval_config
from patchalign.envs.calvin.evaluate import evaluate_calvin
from patchalign.envs.calvin.oracle import CalvinExpertOracle
from patchalign.train.config import load_preset
from patchalign.train.feature_cache import sampler_config_for

execute = int(sys.argv[1])
cfg = load_preset("calvin_cpu").to_dict()
config = calvin_eval_config(cfg, dataset_dir="/work/runs/calvin_split_D", tasks=["move_slider_right"], episodes=1,
                            max_steps=200, execute_steps=execute)
oracle = CalvinExpertOracle(sampler_config_for(load_preset("calvin_cpu")), max_steps=config.max_steps)
orig_bind = oracle.bind_subtask
state = {}
def bind(sim, o, task, info):
    state["sim"] = sim
    return orig_bind(sim, o, task, info)
oracle.bind_subtask = bind
class Probe:
    def bind_subtask(self, *a):
        return bind(*a)
    def __call__(self, batch):
        return predictor(batch)
def predictor(batch):
    plan = oracle(batch)
    sc = state["sim"].scene()
    p = np.asarray(plan)[0]
    print(f"slider {100*sc.doors['slider']:6.2f} cm  tcp {np.round(sc.tcp_position,3)}  plan len {100*np.linalg.norm(np.diff(p[:,:3],axis=0),axis=1).sum():5.2f} cm  end {np.round(p[-1,:3],3)} grip {p[0,7]:.2f}->{p[-1,7]:.2f}", flush=True)
    return plan
evaluate_calvin(Probe(), config)
