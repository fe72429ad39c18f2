"""Evaluation: the DTU and Tanks and Temples point-cloud metrics and depth-map error metrics.

- :mod:`.dtu`: the DTU metric (``evaluate_dtu``, ``evaluate_scan``), equal to the MATLAB scripts;
  :mod:`.dtu_data` reads the benchmark's files, :mod:`.thinning` the 0.2 mm reduction,
  :mod:`.neighbours` the KD-tree queries, :mod:`.matfile` the ``.mat`` files (v5 and v7.3),
  :mod:`.visualize` the error-coloured clouds.
- :mod:`.tnt`: the Tanks and Temples metric (``evaluate_tnt``), equal to the benchmark's toolbox;
  :mod:`.tnt_data` reads a scene's files and the crop volume, :mod:`.tnt_plot` draws the curves.
- :mod:`.depth_metrics`: ``depth_error_metrics(pred, gt, mask)`` on tensors or arrays;
  :mod:`.depth_eval` applies it to folders of depth maps.

The modules are imported one by one (``from etmvs_cli.evaluation.dtu import evaluate_dtu``), so
that the DTU metric does not pull in torch.
"""
