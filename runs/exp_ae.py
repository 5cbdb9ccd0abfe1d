import sys, json, time
sys.path.insert(0, "/work/wt14")
import torch
torch.set_num_threads(1)
from meshgpt_model.autoencoder_run import train_autoencoder
from meshgpt_model.training import train_config
cb = int(sys.argv[1]); minutes = float(sys.argv[2]); out = sys.argv[3]
extra = json.loads(sys.argv[4]) if len(sys.argv) > 4 else {}
cfg = train_config("autoencoder", "tiny", max_steps=1000000, time_limit=minutes, eval_every=250, checkpoint_every=100000, device="cpu", log_every=25, **extra.pop("train", {}))
t = train_autoencoder("data/exp/tokenized", out, "tiny", cfg, augment=True, progress=False, model_options={"codebook_size": cb, **extra})
print(json.dumps({"cb": cb, "step": t.step, "final": t.result.final, "seconds": t.result.seconds}))
