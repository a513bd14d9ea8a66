import sys
from pathlib import Path

import torch

# Test helper modules (toy problems) import as top-level modules.
sys.path.insert(0, str(Path(__file__).parent))

# The test networks are tiny: one thread is faster than two, and immune to a busy machine.
torch.set_num_threads(1)
