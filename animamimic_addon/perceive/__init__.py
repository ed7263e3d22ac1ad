"""Perception of the reference frames: canonical view, masks, 2D surface tracks, depth.

* :mod:`.canonical`: ``canonical_view``, ``motion_prompt``, ``save_canonical`` / ``load_canonical``
  (the image and camera handed to an image-to-video model and reused by the fit).
* :mod:`.align`: frame 0 vs the canonical render (misalignment in pixels), aspect-ratio policy.
* :mod:`.masks`: background keying + GrabCut + temporal vote + edge matting; SAM 2 plug-in.
* :mod:`.tracks`: query points on the rest mesh's visible surface, DIS-flow / Lucas-Kanade
  tracking with forward-backward checks and re-acquisition; CoTracker3 / AllTracker plug-ins.
* :mod:`.depth`: normalised depth (``normalise_depth``) from Depth Anything V2 / VGGT plug-ins.
* :mod:`.reference`: ``process(frames, mesh, cam, cfg, cache_dir, ctx)`` -> records.Reference, cached.
* :mod:`.evaluate`: ground truth from rendered clips (tests and benchmarks/perceive.py).

Learned plug-ins load local checkpoints only (``cfg.weights_dir``) and raise
errors.MissingWeights naming the file when it is absent; nothing is downloaded.
"""
