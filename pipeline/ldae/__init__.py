"""The lumitexel autoencoder (L-DAE, Kang et al. 2018 Sec. 5): patterns, decoder, training.

Public entry points: :func:`pipeline.ldae.modelio.load_model` (interface A) and
:func:`pipeline.ldae.train.train` (a generator the studio runs in a worker thread).
"""
