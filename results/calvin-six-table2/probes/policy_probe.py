"""Probe: a checkpoint's plans on move_slider_right (slider joint, tcp, plan length, gripper)."""
import sys, numpy as np
from patchalign.apps.evaluate import calvin_eval_config
from patchalign.envs.calvin.evaluate import evaluate_calvin
from patchalign.envs.predictors import CheckpointPredictor
from patchalign.envs.calvin import evaluate as ev
from patchalign.train.checkpoint import train_config_of

ckpt, task = sys.argv[1], sys.argv[2]
config = calvin_eval_config(train_config_of(ckpt), dataset_dir="/work/runs/calvin_split_D", tasks=[task], episodes=int(sys.argv[3]),
                            max_steps=200)
model = CheckpointPredictor(ckpt, precision="fp32")
sims = []
orig = ev.run_chain
from patchalign.envs.calvin import sim as simmod
orig_as_sim = simmod.as_sim
def as_sim(env, cam="static"):
    s = orig_as_sim(env, cam); sims.append(s); return s
simmod.as_sim = as_sim
def predictor(batch):
    plan = model(batch)
    sc = sims[-1].scene()
    p = np.asarray(plan.detach().float() if hasattr(plan, "detach") else plan)[0]
    print(f"slider {100*sc.doors['slider']:6.2f} drawer {100*sc.doors['drawer']:5.2f} tcp {np.round(sc.tcp_position,3)} width {100*sc.gripper_width:4.1f} cmd {sc.gripper_command:+d} "
          f"plan len {100*np.linalg.norm(np.diff(p[:,:3],axis=0),axis=1).sum():5.2f} first-step {100*np.linalg.norm(p[0,:3]-sc.tcp_position):4.2f} grip {np.round(p[::4,7],2)}", flush=True)
    return plan
evaluate_calvin(predictor, config)
