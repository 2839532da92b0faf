# exogate: the two entry points. Everything they need is installed by the scripts they call.
.PHONY: demo test serve
demo:
	bash deploy/demo.sh
test:
	bash tests/run.sh
serve:
	bash deploy/demo.sh --serve-only
