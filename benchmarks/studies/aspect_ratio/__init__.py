"""What squeezing a non-4:3 input into the model's 96x128 costs against keeping its aspect ratio."""
