"""The application: scene models, the runner, stages, outputs, reports and the command line."""
