"""Mean wrist height above the pelvis (m) of the tables' rows on the first 48 test captions.

    PYTHONPATH=src python tools/wrist_height.py

One caption per clip (its first), 120 frames, seed 0, each row's default sampling; the real
clips' own joints for comparison. A check of whether a row raises the arms more than another
(docs/results.md, the comparison's reading).
"""
import sys, numpy as np, torch
torch.set_num_threads(1)
from dcmotion.pipeline import TextToMotion
from dcmotion.data import HumanML3DFolder
D='/root/.cache/dcmotion/datasets/bandai-namco'
f=HumanML3DFolder(D)
names=(f.split_path('test')).read_text().split()[:48]
caps=[]
for n in names:
    t=(f.root/'texts'/f'{n}.txt').read_text().splitlines()[0].split('#')[0]
    caps.append(t)
def wrists(j):  # (T,22,3): wrists 20,21; pelvis 0; head 15 (t2m)
    return float(np.mean(j[:, [20, 21], 1] - j[:, [0], 1]))
out={}
for run in ['gen_dc','diff_residual','gen_vq','ar_vq']:
    pipe=TextToMotion.from_pretrained(f'/root/runs/tables/{run}')
    res=pipe(caps,[120]*len(caps),seed=0)
    out[run]=np.mean([wrists(j) for j in res.joints])
    print(run, 'mean wrist height above pelvis (m): %.3f'%out[run], flush=True)
real=[]
for n in names:
    j=np.load(f.root/'new_joints'/f'{n}.npy'); real.append(wrists(j))
print('real', '%.3f'%np.mean(real))
