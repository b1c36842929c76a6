"""Robot-side code: the serial link to the microcontroller and its simulator."""
