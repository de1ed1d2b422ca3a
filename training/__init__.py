"""The training consumer: NoMaD samples from artifacts, the sequential loop, checkpoints, evaluation.

* :mod:`training.sample_records`: the record of a drawn sample and its checkpoint form;
* :mod:`training.samples`: NoMaD sample construction (goal offsets, negatives, action normalisation);
* :mod:`training.data`: reading artifacts (missing ones stop the run with the command that builds them),
  in-memory image caches, batch assembly;
* :mod:`training.trainer`: the scene-by-scene loop with method hooks;
* :mod:`training.checkpoint`: atomic full checkpoints and resume;
* :mod:`training.evaluate`: SR, cosine similarities, MSE;
* :mod:`training.results`: the results table, SR(1~X) and Drop;
* :mod:`training.run_dir`: run ids and directories inside the store;
* :mod:`training.launch`: CLI arguments -> configs -> a ready trainer;
* :mod:`training.memory_view`: a run's memory, read back from a checkpoint.
"""
