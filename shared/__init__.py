"""Shared by every gaitpref service: wire schemas, robot model, action space, errors."""
