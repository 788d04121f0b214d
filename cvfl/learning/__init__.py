"""All of learning, no notion of a network: the data sets (reading, finding, downloading), their
non-i.i.d. partition over vehicles and each vehicle's evaluation set, the vehicles' population and diversity index,
the models and the task (what a vehicle trains and evaluates), federated averaging (eq. 1) and the robust aggregation
rules, the emulated poisoning attacks and detection scored against their truth.

Imports only :mod:`cvfl.core`: the MEC server, the vehicles and the programs all build on it.
"""
