"""Scenarios streamed frame by frame: scenario plans and simulation, the scenario pool, Gymnasium environments, the stream recognizer."""
