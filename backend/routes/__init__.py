"""One router per resource; routes parse, call one service, and shape the answer."""
