"""Evaluation, in one home: image metrics (IoU, depth MAE, PSNR), surface metrics, pose errors, the
field's mesh, and the evaluation of a trained run."""
