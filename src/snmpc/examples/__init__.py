"""The shipped models: each a problem and a study (an :class:`~snmpc.Experiment`).

Each module defines ``<name>_problem(...)``, the optimal control problem, and
``experiment(...)``, the study of it over a population of true plants (registered by
name for the command line: ``snmpc campaign tanks ...``):

* :mod:`snmpc.examples.cancer` -- the paper's combined chemotherapy and immunotherapy
  (Section 4), a lower bound on the lymphocytes;
* :mod:`snmpc.examples.tanks` -- two cascaded water tanks, the upper one must not
  overflow;
* :mod:`snmpc.examples.cstr` -- the van de Vusse reactor, stiff kinetics, the reactor
  temperature bounded;
* :mod:`snmpc.examples.cartpole` -- a cart-pole moved fast, its pole's swing bounded;
* :mod:`snmpc.examples.bioreactor` -- a fed-batch penicillin fermentation, the biomass
  bounded;
* :mod:`snmpc.examples.building` -- three office zones over a slab, a comfort band, the
  weather and prices known in advance, occupancy gains unknown, two noisy sensors.

``import snmpc`` does not import them: they are the users of the library, not part of it.
"""
