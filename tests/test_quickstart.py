"""The quickstart must show learning (run in CI, not skipped): `experiments.quickstart --small` trains
the policy F on oracle data of the tiny preset and evaluates it closed-loop with true subgoal images.

Measured (2-core CPU): ~80% one-object oracle_subgoal success with the heatmap head; the flattened
head of the same preset scored 0% (held-out pick error ~0.4 m, chance), so the threshold separates a
policy that acts on subgoal images from one that does not. Stage-1 IoU needs the full quickstart
(tests/test_evaluate.py::test_quickstart_outputs_show_learning checks it on a full run's outputs).
"""
import json
import os
import subprocess
import sys

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_small_quickstart_policy_acts_on_subgoals(tmp_path):
  out = tmp_path / 'qs'
  env = dict(os.environ, PYTHONPATH=_ROOT + os.pathsep + os.environ.get('PYTHONPATH', ''))
  subprocess.run([sys.executable, '-m', 'experiments.quickstart', '--small', '--out', str(out),
                  '--episodes', '64', '--eval_episodes', '32'], check=True, cwd=_ROOT, env=env)
  with open(out / 'quickstart.json') as f:
    r = json.load(f)
  o = r['eval']['oracle_subgoal']
  assert o['episodes'] == 32, o
  # ~40% of L1 rearrange episodes drag one object; fewer than 8 would make the rate meaningless.
  assert o['one_object_episodes'] >= 8, o
  assert o['one_object_success'] > 0.6, o
  # An untrained or position-blind policy places objects ~0.4 m off on average (measured 0.41; this head 0.14).
  assert o['reach_error'] < 0.25, o
