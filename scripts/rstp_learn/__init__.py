"""rstp_learn: the learned part of RSTP (paper section III-A) in PyTorch.

Modules
  config     model / training configuration, the normalisation constants
  model      1D temporal U-Net + 1D ViT obstacle encoder; energy (eps = grad 1/2 ||f||^2) and plain variants
  vjp        the hand-written vector-Jacobian product of the U-Net (eps without autograd; ONNX export route)
  diffusion  cosine schedule (T = 100), training loss, DDIM sampling with inpainting and composition
  data       reader of the `rstp-server datagen` datasets, normalisation
  train      training CLI            (python -m rstp_learn.train --config ...)
  export     ONNX export + manifest  (python -m rstp_learn.export --checkpoint ...)
  ort_model  loader of exported bundles in onnxruntime (checks sha256, names, shapes)
  sample     reference sampler CLI   (python -m rstp_learn.sample ...)

See scripts/rstp_learn/README.md.
"""

__version__ = "0.1.0"
