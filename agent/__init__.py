"""huntswarm agent: one robot's mind (model, controller, estimators, protocol, process shell)."""
