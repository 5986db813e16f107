"""Code shared by every gaitpref service: wire schemas, the robot model, the action space, errors."""
