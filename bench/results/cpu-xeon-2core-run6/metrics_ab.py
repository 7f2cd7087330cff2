"""Old (67740eb) vs current symmetric registration matching, side by side on the same validation scenes."""
import importlib.util, sys, time, numpy as np
spec = importlib.util.spec_from_file_location("metrics_old", "/tmp/metrics_old.py")
old = importlib.util.module_from_spec(spec); spec.loader.exec_module(old)
from miretr_fast import metrics as new
from miretr_fast.data.dataset import SyntheticSceneDataset
from miretr_fast.data.collate import Collate
from miretr_fast.data.config import DataConfig
data = DataConfig()
ds = SyntheticSceneDataset("complete", "val", 2, base_seed=10_000_000, config=data, device="cpu")
for i in range(2):
    b = Collate(data, device="cpu")([ds[i]])
    mp = b["model_points"][0].double().numpy(); gt = b["poses"][0].double().numpy(); d = float(b["diameter"][0])
    rng = np.random.default_rng(0)
    from scipy.spatial.transform import Rotation
    centroid = mp.mean(0)
    noisy = gt.copy(); noisy[:, :3, 3] += rng.normal(size=(len(gt), 3)) * 0.003  # near-correct: ADD decides
    turned = gt.copy()  # turned in place about the posed centroid: ADD fails, ADD-S decides
    for j in range(len(gt)):
        r = Rotation.random(random_state=j).as_matrix()
        c = gt[j, :3, :3] @ centroid + gt[j, :3, 3]
        turned[j, :3, :3] = r @ gt[j, :3, :3]
        turned[j, :3, 3] = c - turned[j, :3, :3] @ centroid
    est = np.concatenate([noisy, turned])
    t0 = time.time(); m_new = new.registration_matches(est, gt, mp, True, d, data.rte_threshold); t1 = time.time()
    m_old = old.registration_matches(est, gt, mp, True, d, data.rte_threshold); t2 = time.time()
    print(f"scene {i} ({b['symmetric'][0]} symmetric): {len(mp)} model points, {len(gt)} instances, {len(est)} estimates: "
          f"old {t2 - t1:.2f} s, new {t1 - t0:.2f} s, same matches {np.array_equal(m_new, m_old)}", flush=True)
