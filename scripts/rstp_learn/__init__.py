"""rstp_learn: the learned part of RSTP (paper section III-A) in PyTorch.

Modules
  config     model / training configuration, the normalisation constants
  model      1D temporal U-Net + 1D ViT obstacle encoder; energy (eps = grad 1/2 ||f||^2) and plain variants
  vjp        the hand-written vector-Jacobian product of the U-Net (eps without autograd; ONNX export route)
  schedule   cosine schedule (T = 100), DDIM step indices and coefficients
  compose    composition of the base model's and the conditional terms' eps (shared / per_model / sum)
  ddim       DDIM sampling with inpainting, x0 clipping and the x0 anchoring ramp
  losses     training input (noised, inpainted), loss weights, eps-prediction loss, batch draws
  data       reader of the `rstp-server datagen` datasets, normalisation
  train      training CLI            (python -m rstp_learn.train --config ...)
  export     ONNX export + manifest  (python -m rstp_learn.export --checkpoint ...)
  ort_model  loader of exported bundles in onnxruntime (checks sha256, names, shapes)
  sample     reference sampler CLI   (python -m rstp_learn.sample ...)

See scripts/rstp_learn/README.md.
"""

__version__ = "0.1.0"
