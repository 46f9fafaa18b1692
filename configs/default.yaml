# The main job (`make run`) and the CLI's default config. The shipped defaults are the field
# defaults of selfpose/config.py (each field's description says what it does), so this file
# sets nothing; put a key here, or in a file of your own given with --config, to change it.
# Among them: the three simulated captured stages (389 / 415 / 429 frames, each with its own
# light and object appearance), 16 physics scenes of 50 frames, 36 + 12 training epochs with
# a 24-epoch plain-ADD warm-up, a 1024-point re-crop, 64-point pose voting, and fine-tuning
# of 12 + 5 epochs on 4 crops per label, ending on a moving average of the weights.
{}
